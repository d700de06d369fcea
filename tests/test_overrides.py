"""``--set KEY=VALUE``: dotted keys, YAML values, checked by the config's own loader; bad input
is one line naming the field (and the ``--set`` that gave it), exit status 2, no files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cam_push import cli
from cam_push.studies import config, gradients, region, sweep_config, tune
from cam_push.studies.config import ConfigError, apply_overrides, parse_override

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("text", "key", "value"),
    [
        ("push.impulse_Ns=20", "push.impulse_Ns", 20),
        ("push.impulse_Ns=2e1", "push.impulse_Ns", 20.0),  # YAML 1.2 exponent, as in a file
        ("controller.cam_enabled=true", "controller.cam_enabled", True),
        ("name=exp1_cam", "name", "exp1_cam"),
        ("push.direction_deg=[0, 180]", "push.direction_deg", [0, 180]),
        ("controller.alpha={x: 0.8, y: 0.9}", "controller.alpha", {"x": 0.8, "y": 0.9}),
        (" controller . mu = 0.4", "controller.mu", 0.4),
        ("name=a=b", "name", "a=b"),  # the first = splits
        ("push.impulse_Ns=", "push.impulse_Ns", None),  # the loader then refuses null
    ],
)
def test_parse_override(text, key, value):
    assert parse_override(text) == (key, value)


@pytest.mark.parametrize("text", ["impulse", "=3", "push..impulse_Ns=3", "push.=3", ".x=1"])
def test_a_malformed_override_is_one_line(text):
    with pytest.raises(ConfigError, match=r"^--set: must be KEY=VALUE with a dotted KEY") as e:
        parse_override(text)
    assert "\n" not in str(e.value)


def test_a_yaml_error_in_the_value_is_one_line():
    with pytest.raises(ConfigError, match=r"^--set push.direction_deg: YAML syntax error") as e:
        parse_override("push.direction_deg=[0, 180")
    assert "\n" not in str(e.value)


def test_apply_overrides_sets_nested_keys_and_leaves_the_source_alone():
    src = {"name": "a", "push": {"impulse_Ns": {"min": 10.0, "max": 44.5, "num": 70}}}
    out = apply_overrides(src, ["push.impulse_Ns.min=5.0", "support=single_right", "name=b"])
    assert out == {
        "name": "b",
        "support": "single_right",
        "push": {"impulse_Ns": {"min": 5.0, "max": 44.5, "num": 70}},
    }
    assert src == {"name": "a", "push": {"impulse_Ns": {"min": 10.0, "max": 44.5, "num": 70}}}


def test_apply_overrides_creates_missing_sections_and_takes_the_last_value():
    out = apply_overrides({"push": None}, ["push.start_s=0.5", "model.friction=0.5", "seed=1"])
    assert out == {"push": {"start_s": 0.5}, "model": {"friction": 0.5}, "seed": 1}
    assert apply_overrides({}, ["seed=1", "seed=2"]) == {"seed": 2}
    assert apply_overrides({}, [("controller.alpha", 0.8)]) == {"controller": {"alpha": 0.8}}


def test_a_key_below_a_setting_that_is_not_a_mapping_is_refused():
    with pytest.raises(
        ConfigError, match=r"^push\.impulse_Ns: is 18\.0 in the config, not a mapping"
    ):
        apply_overrides({"push": {"impulse_Ns": 18.0}}, ["push.impulse_Ns.min=5"])


def test_overrides_of_a_file_validate_as_the_file_does():
    path = ROOT / "configs/simulate.yaml"
    cfg = config.load_config(apply_overrides(path, ["controller.cam_enabled=true", "name=x"]))
    assert cfg.controller.cam_enabled is True and cfg.name == "x"
    assert config.load_config(apply_overrides(path, [])) == config.load_config(path)
    with pytest.raises(ConfigError, match=r"^controller\.alpha: must be a number in \[0, 1\]"):
        config.load_config(apply_overrides(path, ["controller.alpha=1.5"]))
    with pytest.raises(ConfigError, match=r"^controller\.alpah: unknown key \(allowed: "):
        config.load_config(apply_overrides(path, ["controller.alpah=0.5"]))


@pytest.mark.parametrize(
    ("loader", "path", "text", "field"),
    [
        (region.load_region_config, "configs/region.yaml", "search=fastest", "search"),
        (sweep_config.load_sweep_config, "configs/quickstart.yaml", "batch_size=0", "batch_size"),
        (
            gradients.load_grad_config,
            "configs/grad.yaml",
            "grad.params=[alpha_w]",
            "grad.params[0]",
        ),
        (tune.load_tune_config, "configs/tune_quick.yaml", "adam.lr=-1", "adam.lr"),
    ],
)
def test_every_loader_checks_an_override(loader, path, text, field):
    with pytest.raises(ConfigError) as e:
        loader(apply_overrides(ROOT / path, [text]))
    assert e.value.field == field


def test_override_source_names_the_set_that_gave_a_field():
    sets = ["name=x", "controller.alpha=1.5", "pushh.start_s=1", "push.direction_deg=[0, -x]"]
    assert config.override_source("controller.alpha", sets) == "controller.alpha=1.5"
    assert config.override_source("pushh", sets) == "pushh.start_s=1"
    assert config.override_source("push.direction_deg[1]", sets) == "push.direction_deg=[0, -x]"
    assert config.override_source("controller.beta", sets) is None
    assert config.override_source("", sets) is None


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "cam_push.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


# (command, config, --set text, the one-line error after "cam-push: error: ")
BAD_OVERRIDES = [
    (
        "simulate",
        "configs/simulate.yaml",
        "controller.alpha=1.5",
        "controller.alpha: must be a number in [0, 1], got 1.5 (from --set controller.alpha=1.5)",
    ),
    (
        "simulate",
        "configs/simulate.yaml",
        "push.impuls=3",
        "push.impuls: unknown key (allowed: start_s, impulse_Ns, direction_deg, duration_s, "
        "height_offset_m) (from --set push.impuls=3)",
    ),
    (
        "region",
        "configs/region.yaml",
        "controller.l_max=-1",
        "controller.l_max: must be a number in [0, 100], got -1 (from --set controller.l_max=-1)",
    ),
    (
        "sweep",
        "configs/quickstart.yaml",
        "horizon_s",
        "--set: must be KEY=VALUE with a dotted KEY, e.g. push.impulse_Ns=20, got 'horizon_s'",
    ),
    (
        "grad",
        "configs/grad.yaml",
        "push.impulse_Ns.min=5",
        "push.impulse_Ns: is 15.0 in the config, not a mapping, so push.impulse_Ns.min cannot "
        "be set; set push.impulse_Ns itself (--set push.impulse_Ns=VALUE) "
        "(from --set push.impulse_Ns.min=5)",
    ),
    (
        "tune",
        "configs/tune_quick.yaml",
        "iterations=1.5",
        "iterations: must be an integer in [1, 100000], got 1.5 (from --set iterations=1.5)",
    ),
]


@pytest.mark.parametrize(("command", "path", "text", "message"), BAD_OVERRIDES)
def test_a_bad_override_is_one_line_exit_2_no_files(
    tmp_path, capsys, monkeypatch, command, path, text, message
):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "out"
    rc = cli.main([command, path, "--out", str(out), "--set", text])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.strip().splitlines() == [f"cam-push: error: {message}"]
    assert not out.exists()


def test_a_bad_override_in_a_real_process_is_one_line_exit_2_no_files(tmp_path):
    """``python -m cam_push.cli`` as a user runs it: the same one line and nothing else."""
    command, path, text, message = BAD_OVERRIDES[0]
    out = tmp_path / "out"
    p = _cli(command, path, "--out", str(out), "--set", text)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [f"cam-push: error: {message}"]
    assert not out.exists()


def test_every_command_that_reads_a_config_takes_set(capsys):
    for command in ("simulate", "region", "sweep", "grad", "tune"):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        assert "--set KEY=VALUE" in capsys.readouterr().out, command


def test_a_run_with_overrides_records_the_resolved_config(tmp_path):
    """``simulate --set``: the run is the overridden config's, and summary.json records it."""
    import json

    cfg = tmp_path / "run.yaml"
    cfg.write_text(
        "name: t\nhorizon_s: 1.5\npush: {start_s: 0.3, impulse_Ns: 5.0, duration_s: 0.1}\n"
    )
    out = tmp_path / "out"
    sets = ["--set", "name=t_set", "--set", "push.impulse_Ns=6.0", "--set", "seed=3"]
    assert cli.main(["simulate", str(cfg), "--out", str(out), *sets]) == 0
    recorded = json.loads((out / "summary.json").read_text())["config"]
    expected = config.load_config(
        {
            "name": "t_set",
            "horizon_s": 1.5,
            "push": {"start_s": 0.3, "impulse_Ns": 6.0, "duration_s": 0.1},
            "seed": 3,
        }
    )
    assert recorded == config.to_dict(expected)
