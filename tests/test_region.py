"""`cam-push region`: config validation and the batched bisection on a small grid."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from cam_push import cli, config, region

SMALL = {
    "name": "t",
    "horizon_s": 2.5,
    "resolution_Ns": 4.0,
    "batch_size": 2,
    "push": {"start_s": 0.5, "impulse_Ns": {"min": 0.0, "max": 64.0}, "direction_deg": [0, 180]},
    "controller": {"cam_enabled": False},
}


@pytest.mark.parametrize(
    ("bad", "field"),
    [
        ({"push": {"impulse_Ns": {"min": 5, "max": 1}}}, "push.impulse_Ns"),
        ({"push": {"impulse_Ns": {"min": 0, "mx": 1}}}, "push.impulse_Ns.mx"),
        ({"push": {"direction_deg": []}}, "push.direction_deg"),
        ({"support": ["double", "triple"]}, "support[1]"),
        ({"controller": {"alpha": [0.5, 1.5]}}, "controller.alpha[1]"),
        ({"controller": {"cam_enabled": [True, 0]}}, "controller.cam_enabled[1]"),
        ({"push": {"start_s": 5.0}}, "push.start_s"),
        ({"resolution_Ns": 0}, "resolution_Ns"),
    ],
)
def test_bad_region_config_names_the_field(bad, field):
    with pytest.raises(config.ConfigError) as e:
        region.load_region_config(bad)
    msg = str(e.value)
    assert msg.startswith(field + ":") and "\n" not in msg


def test_grid_axes_parse():
    cfg = region.load_region_config(
        {"support": ["double", "single_right"], "controller": {"alpha": [0.7, {"y": 0.8}]}}
    )
    assert cfg.support == ("double", "single_right")
    assert cfg.controller.alpha == ((0.7, 0.7, 0.7), (0.9, 0.8, 0.9))
    assert cfg.push.direction_deg == (0.0,)


def test_bad_config_exit_2_no_files(tmp_path, capsys):
    p = tmp_path / "r.yaml"
    p.write_text("push:\n  impulse_Ns: {min: 3, max: 1}\n")
    assert cli.main(["region", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "push.impulse_Ns" in err[0]
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def small_region(tmp_path_factory):
    out = tmp_path_factory.mktemp("region")
    cfg_path = out / "cfg.yaml"
    import yaml

    cfg_path.write_text(yaml.safe_dump(SMALL))
    assert cli.main(["region", str(cfg_path), "--out", str(out / "res")]) == 0
    return out / "res"


def test_region_brackets_the_boundary(small_region):
    df = pd.read_parquet(small_region / "boundary.parquet")
    assert len(df) == 2 and set(df.direction_deg) == {0.0, 180.0}
    for col in (
        "direction_deg",
        "cam_enabled",
        "support",
        "alpha_x",
        "alpha_y",
        "beta_x",
        "beta_y",
        "max_impulse_Ns",
    ):
        assert col in df
    assert (df.status == "ok").all()
    # bracket width is the resolution; the plain balancer's forward limit is ~25 N s (0.1 s
    # pushes; docs/balancer.md), and the sole is symmetric about the ankle only roughly
    assert np.all(df.upper_bracket_Ns - df.max_impulse_Ns <= 4.0 + 1e-9)
    fwd = df[df.direction_deg == 0].max_impulse_Ns.item()
    assert 16.0 <= fwd <= 28.0
    meta = json.loads((small_region / "meta.json").read_text())
    assert meta["config"]["push"]["direction_deg"] == [0.0, 180.0]
    assert (small_region / "region.png").read_bytes()[:4] == b"\x89PNG"
