# Communication and process faults on the paper's fleet: a partition {1,2} | {3,4,5}
# (samples 20-35), a one-way link blackout (V1 -> V3, samples 45-60) and V5 killed at
# sample 65. Both engines give byte-identical telemetry and channel records for it.
run: {name: comm_faults, seed: 3, samples: 90}
fleet: {vehicles: 5}
chaos:
  - {kind: partition, start_s: 20, end_s: 35, groups: [[1, 2], [3, 4, 5]]}
  - {kind: drop_link, start_s: 45, end_s: 60, src: 1, dst: 3}
faults:
  - {vehicle: 5, at_sample: 65, kind: kill}
