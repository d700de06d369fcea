"""The run configuration: defaults, per-axis gains, and one-line errors naming the field."""

from __future__ import annotations

import dataclasses
import json

import pytest
import yaml

from cam_push.studies import config
from cam_push.studies.config import ConfigError, load_config

PAPER_EXPERIMENT_1 = """\
name: paper_push_1
support: double
horizon_s: 4.0
push:
  start_s: 1.0
  impulse_Ns: 18.0
  direction_deg: 0.0
  duration_s: 0.435
controller:
  alpha: {x: 0.9, y: 0.9}
  beta: 0.4
  mu: 0.7
seed: 3
"""


def _error(source) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(source)
    msg = str(info.value)
    assert "\n" not in msg and msg.strip() == msg and msg
    return msg


def test_defaults_from_the_dataclasses():
    cfg = load_config({})
    assert cfg == config.SimConfig()
    assert cfg.name == "exp" and cfg.support == "double" and cfg.horizon_s == 3.0
    assert cfg.push == config.PushConfig(1.0, 18.0, 0.0, 0.1, 0.0)
    assert cfg.controller.cam_enabled is False
    assert cfg.controller.alpha == (0.9, 0.9, 0.9)
    assert cfg.controller.beta == (0.4, 0.4, 0.4)
    assert cfg.controller.mu == 0.5
    assert cfg.seed == 0
    # Partial sections keep the defaults of the keys they omit; an empty section is all defaults.
    assert load_config({"push": {"impulse_Ns": 12}}).push.duration_s == 0.1
    assert load_config({"push": None}).push == config.PushConfig()


def test_yaml_file_and_round_trip(tmp_path):
    path = tmp_path / "exp1.yaml"
    path.write_text(PAPER_EXPERIMENT_1)
    cfg = load_config(path)
    assert cfg.name == "paper_push_1" and cfg.seed == 3 and cfg.horizon_s == 4.0
    assert cfg.push.duration_s == 0.435 and cfg.push.height_offset_m == 0.0
    assert cfg.controller.alpha == (0.9, 0.9, 0.9)  # z from the default
    assert cfg.controller.mu == 0.7
    assert isinstance(cfg.push.impulse_Ns, float) and isinstance(cfg.seed, int)
    d = config.to_dict(cfg)
    assert json.loads(json.dumps(d)) == d  # JSON-serializable as it stands
    assert load_config(d) == cfg  # and a valid config again
    assert load_config(str(path)) == cfg
    hash(cfg)  # frozen and hashable (usable as a jit static argument)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 4


@pytest.mark.filterwarnings("ignore::cam_push.studies.config.ConfigWarning")  # CAM off: no effect
def test_per_axis_gains():
    c = load_config({"controller": {"alpha": 0.7, "beta": {"x": 0.3, "y": 0.5, "z": 1.0}}})
    assert c.controller.alpha == (0.7, 0.7, 0.7)
    assert c.controller.beta == (0.3, 0.5, 1.0)
    c = load_config({"controller": {"alpha": {"y": 0.8}}})
    assert c.controller.alpha == (0.9, 0.8, 0.9)
    assert config.to_dict(c)["controller"]["alpha"] == {"x": 0.9, "y": 0.8, "z": 0.9}
    # Integers are numbers: 1 is a valid alpha and comes back as a float.
    assert load_config({"controller": {"alpha": 1}}).controller.alpha == (1.0, 1.0, 1.0)


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        ({"push": {"impulse_Ns": -3}}, "push.impulse_Ns: must be a number >= 0, got -3"),
        (
            {"controller": {"alpha": {"x": 1.5}}},
            "controller.alpha.x: must be a number in [0, 1], got 1.5",
        ),
        ({"controller": {"alpha": 1.5}}, "controller.alpha: must be a number in [0, 1], got 1.5"),
        ({"controller": {"beta": 0}}, "controller.beta: must be a number in (0, 1], got 0"),
        (
            {"controller": {"beta": {"z": 0.0}}},
            "controller.beta.z: must be a number in (0, 1], got 0.0",
        ),
        ({"controller": {"mu": 2.5}}, "controller.mu: must be a number in (0, 2], got 2.5"),
        (
            {"joint_rate_fraction": 0},
            "joint_rate_fraction: must be a number in (0, 1], got 0",
        ),
        (
            {"joint_range_fraction": 1.5},
            "joint_range_fraction: must be a number in (0, 1], got 1.5",
        ),
        (
            {"controller": {"l_max": {"y": -1}}},
            "controller.l_max.y: must be a number in [0, 100], got -1",
        ),
        ({"push": {"duration_s": 0}}, "push.duration_s: must be a number > 0, got 0"),
        ({"push": {"start_s": -0.1}}, "push.start_s: must be a number >= 0, got -0.1"),
        (
            {"push": {"height_offset_m": 0.31}},
            "push.height_offset_m: must be a number in [-0.3, 0.3], got 0.31",
        ),
        (
            {"push": {"direction_deg": float("nan")}},
            "push.direction_deg: must be a number, got nan",
        ),
        ({"horizon_s": 0.0}, "horizon_s: must be a number > 0, got 0.0"),
        ({"seed": -1}, "seed: must be an integer >= 0, got -1"),
        ({"seed": 1.5}, "seed: must be an integer >= 0, got 1.5"),
        (
            {"support": "single_left"},
            "support: must be one of double | single_right, got 'single_left'",
        ),
        ({"name": ""}, "name: must be a non-empty string, got ''"),
    ],
)
def test_range_errors(data, expected):
    assert _error(data) == expected


@pytest.mark.parametrize(
    ("data", "field", "got"),
    [
        ({"push": {"impulse_Ns": "18"}}, "push.impulse_Ns", "got '18' (a string"),
        ({"push": {"impulse_Ns": "lots"}}, "push.impulse_Ns", "got 'lots' (a string)"),
        ({"push": {"impulse_Ns": True}}, "push.impulse_Ns", "got true (a boolean)"),
        ({"horizon_s": False}, "horizon_s", "got false (a boolean)"),
        ({"seed": True}, "seed", "got true (a boolean)"),
        ({"controller": {"alpha": True}}, "controller.alpha", "got true (a boolean)"),
        ({"controller": {"alpha": {"x": "0.9"}}}, "controller.alpha.x", "got '0.9' (a string"),
        ({"controller": {"alpha": [0.9, 0.9]}}, "controller.alpha", "got [0.9, 0.9] (a list)"),
        ({"controller": {"cam_enabled": 1}}, "controller.cam_enabled", "true or false, got 1"),
        ({"controller": {"cam_enabled": "no"}}, "controller.cam_enabled", "got 'no'"),
        ({"push": {"impulse_Ns": None}}, "push.impulse_Ns", "got null"),
        ({"name": 7}, "name", "got 7"),
    ],
)
def test_type_errors(data, field, got):
    msg = _error(data)
    assert msg.startswith(f"{field}: must be ")
    assert got in msg


def test_exponent_floats_are_numbers(tmp_path):
    """YAML 1.2 floats: 1e-3 and 5E2 (no dot, no sign) read as numbers, as scientists write
    them; PyYAML alone (YAML 1.1) reads them as text."""
    path = tmp_path / "exp.yaml"
    path.write_text("horizon_s: 5E0\npush: {impulse_Ns: 1e1, duration_s: 1e-1, start_s: 2.5e-1}\n")
    cfg = load_config(path)
    assert (cfg.horizon_s, cfg.push.impulse_Ns) == (5.0, 10.0)
    assert (cfg.push.duration_s, cfg.push.start_s) == (0.1, 0.25)
    assert config.load_yaml("a: [1e3, -2E-2, +3e+1, .5e1, 1.0e3, 7, 12e, 1e3x]") == {
        "a": [1000.0, -0.02, 30.0, 5.0, 1000.0, 7, "12e", "1e3x"]
    }
    assert yaml.safe_load("a: 1e3") == {"a": "1e3"}  # PyYAML's own loader is unchanged
    # A number in quotes is still text, and the message says how to write it.
    msg = _error({"push": {"impulse_Ns": "1e3"}})
    assert msg == (
        "push.impulse_Ns: must be a number >= 0, got '1e3' (a string; write the number "
        "without quotes)"
    )


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("push:\n  impulse_Ns: 5\npush:\n  impulse_Ns: 9\n", "push"),
        ("push:\n  impulse_Ns: 5\n  impulse_Ns: 9\n", "push.impulse_Ns"),
        ("controller: {alpha: {x: 0.5, x: 0.6}}\n", "controller.alpha.x"),
        ("name: a\nname: b\n", "name"),
    ],
)
def test_duplicate_keys_are_errors(tmp_path, text, field):
    from cam_push.studies import region, sweep_config

    path = tmp_path / "dup.yaml"
    path.write_text(text)
    for loader in (load_config, region.load_region_config, sweep_config.load_sweep_config):
        with pytest.raises(ConfigError) as info:
            loader(path)
        assert info.value.field == field and "duplicate key" in str(info.value)
        assert "\n" not in str(info.value)


def test_push_must_end_within_the_horizon_in_every_command():
    """start 2.9 s + 0.435 s in a 3 s run: refused by simulate (and grad, video) as by region,
    sweep and tune, naming the push's start."""
    from cam_push.studies import gradients, region, sweep_config, tune

    late = {"horizon_s": 3.0, "push": {"start_s": 2.9, "duration_s": 0.435}}
    for loader in (load_config, gradients.load_grad_config, region.load_region_config):
        with pytest.raises(ConfigError, match=r"^push\.start_s: the push must end within"):
            loader(late)
    with pytest.raises(ConfigError, match=r"^push\.start_s: "):
        sweep_config.load_sweep_config(late)
    with pytest.raises(ConfigError, match=r"^pushes\.start_s: "):
        tune.load_tune_config({"horizon_s": 3.0, "pushes": {"start_s": 2.9, "duration_s": 0.435}})
    assert load_config({"horizon_s": 3.0, "push": {"start_s": 2.5, "duration_s": 0.5}})


def test_cam_only_values_warn_when_cam_is_off():
    from cam_push.studies import region, sweep_config

    with pytest.warns(config.ConfigWarning) as rec:
        load_config({"controller": {"alpha": 0.5, "beta": {"y": 0.3}, "mu": 0.7}})
    msgs = [str(w.message) for w in rec]
    assert msgs == [
        "controller.alpha: has no effect with controller.cam_enabled false (it acts through "
        "the CAM hip strategy)",
        "controller.beta: has no effect with controller.cam_enabled false (it acts through "
        "the CAM hip strategy)",
    ]  # mu acts on the balancer's wrench QP: no warning
    with pytest.warns(config.ConfigWarning, match="controller.ql"):
        sweep_config.load_sweep_config({"controller": {"cam_enabled": [False], "ql": [1, 2]}})
    with pytest.warns(config.ConfigWarning, match="controller.l_max"):
        region.load_region_config({"controller": {"l_max": 8.0}})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_config({"controller": {"cam_enabled": True, "alpha": 0.5}})
        sweep_config.load_sweep_config({"controller": {"cam_enabled": [False, True], "alpha": 0.5}})
        region.load_region_config({"controller": {"cam_enabled": [True], "beta": 0.5}})
        load_config({"controller": {"mu": 0.7}})


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (
            {"push": {"impuls": 18}},
            "push.impuls: unknown key (allowed: start_s, impulse_Ns, direction_deg, duration_s, "
            "height_offset_m)",
        ),
        (
            {"horizon": 3},
            "horizon: unknown key (allowed: name, support, horizon_s, joint_rate_fraction, "
            "joint_range_fraction, push, controller, model, margin, seed)",
        ),
        (
            {"controller": {"alpha": {"w": 0.5}}},
            "controller.alpha.w: unknown key (allowed: x, y, z)",
        ),
        (
            {"controller": {"gain": 1}},
            "controller.gain: unknown key (allowed: cam_enabled, alpha, beta, mu, kp, ql, qp, ka, "
            "l_max)",
        ),
        ({"push": [18.0]}, "push: must be a mapping of settings, got a list"),
        ({"controller": 3}, "controller: must be a mapping of settings, got int"),
    ],
)
def test_unknown_keys_and_bad_sections(data, expected):
    assert _error(data) == expected


def test_margin_kinds_are_the_metrics_ones():
    """config.MARGINS spells metrics.MARGINS (config does not import JAX to read a file)."""
    from cam_push.sim import metrics

    assert config.MARGINS == metrics.MARGINS
    assert _error({"margin": "distance"}).startswith("margin: must be one of")


def test_cam_enabled_true_and_false():
    assert load_config({"controller": {"cam_enabled": True}}).controller.cam_enabled is True
    assert load_config({"controller": {"cam_enabled": False}}).controller.cam_enabled is False


def test_file_errors(tmp_path):
    missing = tmp_path / "nope.yaml"
    assert _error(missing) == f"config file not found: {missing}"

    broken = tmp_path / "broken.yaml"
    broken.write_text("push:\n  impulse_Ns: [1, 2\n  duration_s: 0.1\n")
    msg = _error(broken)
    assert msg.startswith(f"{broken}: YAML syntax error at line ")

    tabs = tmp_path / "tabs.yaml"
    tabs.write_text("push:\n\timpulse_Ns: 1\n")
    assert "YAML syntax error" in _error(tabs)

    listy = tmp_path / "list.yaml"
    listy.write_text("- name: exp\n- seed: 1\n")
    assert _error(listy) == f"{listy}: top level must be a mapping, got a list"

    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("just text\n")
    assert _error(scalar) == f"{scalar}: top level must be a mapping, got a string"

    empty = tmp_path / "empty.yaml"
    empty.write_text("# nothing here\n")
    assert _error(empty) == f"{empty}: top level must be a mapping, got an empty file"

    assert _error(tmp_path).startswith(f"cannot read config file {tmp_path}")

    assert _error([1, 2]) == "top level must be a mapping, got a list"


def test_error_carries_field():
    with pytest.raises(ConfigError) as info:
        load_config({"controller": {"beta": {"y": 2}}})
    assert info.value.field == "controller.beta.y"
    assert "(0, 1]" in info.value.message


def test_spec_machinery_is_reusable():
    """A new section built from the same specs validates the same way (what sweeps build on)."""

    @dataclasses.dataclass(frozen=True)
    class Grid:
        num: int = config.option(5, config.Integer(lo=1))
        gain: tuple = config.option((1.0, 1.0, 1.0), config.PerAxis(config.Number(lo=0.0)))

    assert config.parse_section(Grid, {"num": 3, "gain": {"z": 2}}, "sweep") == Grid(
        3, (1.0, 1.0, 2.0)
    )
    with pytest.raises(ConfigError, match=r"^sweep\.num: must be an integer >= 1, got 0$"):
        config.parse_section(Grid, {"num": 0}, "sweep")


def _shipped_configs():
    """Every ``configs/*.yaml`` with the command its first lines name (``cam-push CMD`` or
    ``sweeps/grad_check.py``, which reads a grad config)."""
    import re
    from pathlib import Path

    out = []
    for path in sorted((Path(__file__).parents[1] / "configs").glob("*.yaml")):
        head = path.read_text()[:400]
        m = re.search(r"cam-push (simulate|region|sweep|grad|tune)\b", head)
        cmd = m.group(1) if m else ("grad" if "grad_check.py" in head else None)
        out.append(pytest.param(path, cmd, id=path.name))
    return out


@pytest.mark.parametrize(("path", "cmd"), _shipped_configs())
def test_every_shipped_config_validates(path, cmd):
    """A shipped config that its own command would refuse (a renamed key, a range) fails here,
    not in a user's run; its header says which command reads it."""
    from cam_push.studies import gradients, region, sweep_config, tune

    loaders = {
        "simulate": load_config,
        "region": region.load_region_config,
        "sweep": sweep_config.load_sweep_config,
        "grad": gradients.load_grad_config,
        "tune": tune.load_tune_config,
    }
    assert cmd in loaders, f"{path.name}: its header names no command"
    loaders[cmd](path)
