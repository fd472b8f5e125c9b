"""Run configs: every file in configs/ validates; bad input names the file and the key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from fleet_agents.config import (
    RunConfig,
    apply_overrides,
    config_hash,
    dump_config,
    load_config,
    parse_config,
)
from fleet_agents.errors import ConfigError

CONFIGS = sorted(Path(__file__).parent.parent.joinpath("configs").glob("*.yaml"))


def test_there_are_configs() -> None:
    assert {p.name for p in CONFIGS} >= {"paper.yaml", "lossy.yaml", "fleet10.yaml", "fleet20.yaml"}


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_config_validates_and_round_trips(path: Path) -> None:
    config = load_config(path)
    again = parse_config(yaml.safe_load(dump_config(config)))
    assert again == config
    assert config_hash(again) == config_hash(config)
    assert config.reference_inputs().shape == (config.run.samples + config.controller.horizon, 3)


def test_paper_config_is_the_papers_section_5() -> None:
    c = load_config(Path("configs/paper.yaml"))
    assert (c.fleet.vehicles, c.run.samples, c.controller.horizon) == (5, 150, 5)
    w = c.controller.weights
    assert (w.rho_x, w.rho_y, w.rho_theta, w.mu, w.sigma, w.eta) == (1, 10, 200, 0.5, 1, 0.4)
    lim = c.controller.limits
    assert (
        lim.v_min,
        lim.v_max,
        lim.dv_max,
        lim.s_min,
        lim.s_max,
        lim.ds_max,
        lim.w_max,
        lim.dw_max,
    ) == (0.2, 0.5, 0.1, -0.1, 0.1, 0.05, 0.1, 0.05)
    assert c.reference.kind == "random"
    assert min(c.sensors.noise_std) > 0


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("fleet:\n  vehicels: 3\n", r"fleet\.vehicels: unknown key \(did you mean 'vehicles'\?\)"),
        ("run:\n  samples: many\n", r"run\.samples: Input should be a valid integer"),
        ("controller:\n  horizon: true\n", r"controller\.horizon: Input should be a valid integer"),
        ("run:\n  samples: 0\n", r"run\.samples: Input should be greater than or equal to 1"),
        ("channel:\n  loss: {kind: bernoulli, rate: 1.5}\n", r"channel\.loss\.bernoulli\.rate"),
        ("channel:\n  loss: {kind: magic}\n", r"channel\.loss: Input tag 'magic'"),
        ("controller:\n  limits: {v_min: 0.6}\n", "v_min must be <= v_max"),
        (
            "controller:\n  consistency_m: -0.1\n",
            r"controller\.consistency_m: Input should be greater than or equal to 0",
        ),
        ("controller:\n  limits: {v_max: 12}\n", r"v_max: expected a value in \[-10.0, 10.0\]"),
        (
            "controller:\n  homing_terminal_weight: 0.5\n",
            r"controller\.homing_terminal_weight: Input should be greater than or equal to 1",
        ),
        (
            "controller:\n  homing_heading_weight: -1\n",
            r"controller\.homing_heading_weight: Input should be greater than or equal to 0",
        ),
        ("channel:\n  cdma: {processing_gain: 31}\n", "cdma needs link_budget"),
        ("sensors:\n  noise_std: [0.1, 0.1]\n", r"sensors\.noise_std: List should have at least 3"),
        ("chaos:\n  - {kind: blackout, start_s: 1, end_s: 2}\n", r"chaos\.0\.blackout\.vehicle"),
        ("chaos:\n  - {kind: drop_link, start_s: 5, end_s: 2, src: 1, dst: 2}\n", "end_s"),
        ("- 1\n- 2\n", "expected a mapping at the top level, got list"),
        (
            "faults:\n  - {vehicle: 1, at_sample: 3, kind: modem, mode: bias}\n",
            r"faults\.0: .*kind modem is one of dead, mute, deaf; got 'bias'",
        ),
        (
            "faults:\n  - {vehicle: 1, at_sample: 3, kind: actuator, mode: mute}\n",
            r"faults\.0: .*kind actuator is one of stuck, bias; got 'mute'",
        ),
        ("run: [unclosed\n", "not valid YAML: expected ',' or ']', but got '<stream end>', line 2"),
        ("a: b: c\n", r"not valid YAML: mapping values are not allowed here, line 1, column 5$"),
        # the codec decodes no acoustic frame over 64 bytes; run ids are at most 64 long
        (
            "channel:\n  max_message_bytes: 65\n",
            r"channel\.max_message_bytes: .* less than or equal to 64",
        ),
        ("run:\n  name: " + "a" * 58 + "\n", r"run\.name: String should match pattern"),
    ],
)
def test_bad_config_names_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_the_consistency_rule_is_set_or_turned_off_in_the_controller_section() -> None:
    assert parse_config({}).controller.settings().consistency_m == 0.1
    off = parse_config({"controller": {"consistency_m": None}})
    assert off.controller.settings().consistency_m is None
    assert parse_config({"controller": {"consistency_m": 0.05}}).controller.consistency_m == 0.05
    three = parse_config({"controller": {"consistency_samples": 3}}).controller.settings()
    assert three.consistency_samples == 3
    long = parse_config({"controller": {"consistency_samples": 9}}).controller.settings()
    assert long.consistency_steps == long.horizon  # at most the horizon


def test_a_modem_fault_is_a_dead_modem_unless_it_says_mute_or_deaf() -> None:
    faults = [
        {"vehicle": 1, "at_sample": 3, "kind": "modem"},
        {"vehicle": 2, "at_sample": 3, "kind": "modem", "mode": "mute"},
        {"vehicle": 3, "at_sample": 3, "kind": "actuator"},
    ]
    c = parse_config({"faults": faults})
    assert [f.mode for f in c.faults] == ["dead", "mute", "bias"]


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_a_directory_or_an_unreadable_file_is_one_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(ConfigError, match="expected a config file, got a directory"):
        load_config(tmp_path)
    path = _write(tmp_path, "run: {}\n")

    def denied(*args: object, **kwargs: object) -> str:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_text", denied)
    with pytest.raises(ConfigError, match="cannot read the config file: Permission denied"):
        load_config(path)


def test_overrides() -> None:
    c = load_config(
        Path("configs/paper.yaml"),
        [
            "run.samples=20",
            "channel.loss={kind: gilbert_elliott, loss_rate: 0.3, mean_burst: 2}",
            "fleet.v0_start=[1, 2, 0]",
        ],
    )
    assert c.run.samples == 20
    assert c.channel.loss.kind == "gilbert_elliott"
    assert c.fleet.v0_start == [1, 2, 0]
    with pytest.raises(ConfigError, match=r"expected key\.path=value"):
        apply_overrides({}, ["run.samples"])
    with pytest.raises(ConfigError, match=r"(?s)with --set overrides.*run\.smples: unknown key"):
        load_config(Path("configs/paper.yaml"), ["run.smples=3"])


def test_defaults_are_a_valid_config() -> None:
    assert RunConfig() == parse_config({})


def test_explicit_shapes_per_fleet_size(tmp_path: Path) -> None:
    """The set S from a config: a column of 3 for n = 3, wedges for the other sizes."""
    text = """fleet:
  vehicles: 5
  shapes:
    3: {parents: [0, 1, 2], offsets: [[2, 0, 0], [2, 0, 0], [2, 0, 0]]}
"""
    path = tmp_path / "shapes.yaml"
    path.write_text(text)
    config = load_config(path)
    from fleet_agents.formation.hierarchy import formation_for

    f = formation_for(config.shape_set(), {4, 5})
    assert f.shape is not None
    assert f.shape.parents == (0, 1, 2)
    assert [f.leader(v) for v in f.assignment] == [0, 1, 2]
    assert config.shape_set().shape(4).parents == (0, 1, 1, 2)  # the default wedge
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "fleet:\n  shapes:\n    3: {parents: [0, 2, 1], offsets: [[1,0,0],[1,0,0],[1,0,0]]}\n"
    )
    with pytest.raises(ConfigError, match="slot 2 must follow a slot in"):
        load_config(bad)


def test_json_config_loads_like_the_yaml_one(tmp_path: Path) -> None:
    config = load_config(Path("configs/lossy.yaml"))
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config.model_dump(mode="json")))
    assert load_config(path) == config
    (tmp_path / "bad.json").write_text('{"run": {"samples": 10},')
    with pytest.raises(ConfigError, match=r"bad\.json: not valid JSON"):
        load_config(tmp_path / "bad.json")
    (tmp_path / "typo.json").write_text('{"run": {"sampels": 10}}')
    with pytest.raises(ConfigError, match=r"(?s)typo\.json.*run\.sampels: unknown key"):
        load_config(tmp_path / "typo.json")
