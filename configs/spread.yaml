# A spread-out fleet, for scaling: a wedge 50 m apart and modems that reach 700 m, so a
# glider has about 18 others within range whatever the size of the fleet (the median at
# 250 vehicles; 9-23). `fleet bench fleet --config configs/spread.yaml` scales it.
run: {name: spread, seed: 5, samples: 60}
fleet: {vehicles: 50, shape: {kind: wedge, along: 50.0, across: 50.0}}
reference: {kind: straight, speed: 0.3}
channel: {max_range_m: 700.0}
