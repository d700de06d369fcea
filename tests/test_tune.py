"""Gradients of the recovery margin, the boundary gradient and the tuner, on the CPU.

The closed-loop checks share one simulator (double support, CAM on, a short horizon with the
push early) and one compiled primal and one compiled forward-mode function of fixed batch shape
(module-scoped fixtures); the CLI tests run configs of the same shapes, so they hit the
persistent compilation cache.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
import yaml

from cam_push import cli
from cam_push.sim import metrics, rollout
from cam_push.sim import push as push_mod
from cam_push.studies import config, gradients, tune

HORIZON = 1.0  # s
START = 0.3  # s, push start
B = 2  # pushes of the AD-vs-FD check (fixed batch shape)
# The CI check: the sagittal CAM parameters and a gain. The acceptance run over 10 pushes and
# all 11 parameters costs ~25 min on a 2-core CPU (docs/tuning.md has its numbers).
FD_NAMES = ("alpha_y", "beta_y", "kp")
FD_REL = 1e-4
IMPULSE = 16.0  # N s, recovered in every direction, CAM active (I* >= 22 N s here)
REPORT = os.environ.get("CAM_PUSH_TUNE_REPORT")  # a JSON path: the measured numbers go there


def _report(key, value):
    if not REPORT:
        return
    data = json.loads(Path(REPORT).read_text()) if Path(REPORT).exists() else {}
    data[key] = value
    Path(REPORT).write_text(json.dumps(data, indent=1))


def _pushes(impulses, directions, dtype=jnp.float64) -> push_mod.PushParams:
    n = len(impulses)
    return push_mod.PushParams(
        impulse_Ns=jnp.asarray(impulses, dtype),
        direction_deg=jnp.asarray(directions, dtype),
        duration_s=jnp.full(n, 0.1, dtype),
        start_s=jnp.full(n, START, dtype),
        height_offset_m=jnp.zeros(n, dtype),
    )


# --------------------------------------------------------------------------------------------
# Cheap: transforms, soft-min, Adam, configs


def test_transforms_keep_ranges_and_invert():
    rng = np.random.default_rng(0)
    u = jnp.asarray(rng.normal(0, 30, (200, gradients.N_THETA)))
    th = np.asarray(jax.vmap(gradients.from_unconstrained)(u))
    assert np.all((th[:, :3] > 0) & (th[:, :3] < 1))  # alpha in [0, 1]
    assert np.all((th[:, 3:6] > 0) & (th[:, 3:6] <= 1))  # beta in (0, 1]
    assert np.all(th[:, 6:10] > 0)  # gains
    assert np.all((th[:, 10] > 0) & (th[:, 10] <= 2))  # mu in (0, 2]
    theta = gradients.design_to_vector(rollout.default_design())
    back = gradients.from_unconstrained(gradients.to_unconstrained(theta))
    np.testing.assert_allclose(np.asarray(back), np.asarray(theta), rtol=1e-12)
    # the transform's derivative is what the tuner's chain rule uses: check it
    u0 = gradients.to_unconstrained(theta)
    d = tune._du_dtheta_jac(u0)
    h = 1e-6
    fd = (gradients.from_unconstrained(u0 + h) - gradients.from_unconstrained(u0 - h)) / (2 * h)
    np.testing.assert_allclose(d, np.asarray(fd), rtol=1e-6)


def test_design_vector_roundtrip_names():
    d = rollout.default_design()._replace(kp=jnp.asarray(2.5), mu=jnp.asarray(0.7))
    v = gradients.design_to_vector(d)
    assert v.shape == (11,)
    named = dict(zip(gradients.NAMES, map(float, v), strict=True))
    assert named == pytest.approx(rollout.design_of(d))
    assert jax.tree.all(jax.tree.map(jnp.array_equal, gradients.design_from_vector(v), d))


def test_softmin_between_min_and_mean_and_weights():
    x = jnp.array([1.0, 2.0, 5.0])
    for k in (0.01, 0.5, 10.0):
        s = float(tune.softmin(x, k))
        assert 1.0 - 1e-12 <= s <= float(x.mean()) + 1e-12
    assert float(tune.softmin(x, 1e-3)) == pytest.approx(1.0, abs=2e-3)
    w = tune.softmin_weights(x, 0.5)
    g = jax.grad(lambda y: tune.softmin(y, 0.5))(x)
    np.testing.assert_allclose(w, np.asarray(g), rtol=1e-12)


def test_fd_gradient_of_a_design_stack_equals_one_call_per_design():
    """Central differences of a known smooth 'margin' (no rollout): exact for a quadratic,
    and a (P, 11) stack of designs gives each design's (B, k) block of the one-design call."""
    rng = np.random.default_rng(3)
    w = rng.normal(size=gradients.N_THETA)
    c = rng.normal(size=gradients.N_THETA)

    def margin_batch(theta, pushes):  # m = w.theta + I (theta - c)^2 / 2, per row
        th = np.asarray(theta)
        imp = np.asarray(pushes.impulse_Ns)
        m = th @ w + 0.5 * imp * np.sum((th - c) ** 2, axis=1)
        return m, m > 0

    names = ("alpha_y", "beta_y", "kp")
    idx = [gradients.NAMES.index(n) for n in names]
    pushes = _pushes(np.array([1.0, 2.0, 3.0]), np.zeros(3))
    base = np.asarray(gradients.design_to_vector(rollout.default_design()))
    stack = base + 0.1 * rng.normal(size=(4, gradients.N_THETA))
    fd = gradients.fd_gradient(margin_batch, stack, pushes, names, 1e-3)
    assert fd.shape == (4, 3, 3)
    for p_, th in enumerate(stack):
        one = gradients.fd_gradient(margin_batch, th, pushes, names, 1e-3)
        np.testing.assert_allclose(fd[p_], one, rtol=1e-9, atol=1e-9)  # BLAS order
        exact = w[idx][None] + np.asarray(pushes.impulse_Ns)[:, None] * (th - c)[idx][None]
        np.testing.assert_allclose(one, exact, rtol=1e-7, atol=1e-9)


def test_ad_agrees_is_the_documented_rule():
    """``|AD - FD| <= max(rel |FD|, abs)``, elementwise (``cam-push grad --fd``)."""
    ad = np.array([1.0, 1.0, 0.0, 0.967])
    fd = np.array([0.8, 0.7, 0.019, 0.311])  # 25 % of 0.8 = 0.2: agrees; 0.3 > 0.175: not
    np.testing.assert_array_equal(
        gradients.ad_agrees(ad, fd, 0.25, 0.02), [True, False, True, False]
    )
    assert gradients.ad_agrees(0.0, 0.03, 0.25, 0.02) is False


def test_adam_converges_on_a_quadratic():
    c = jnp.array([1.0, -2.0, 0.5, 3.0])
    scale = jnp.array([1.0, 10.0, 0.1, 3.0])  # ill-conditioned on purpose

    def f(x):
        return -jnp.sum(scale * (x - c) ** 2)  # maximized at c

    s = tune.AdamSettings(lr=0.05)

    @jax.jit
    def run(x):
        def body(_, c):
            x, st = c
            return tune.adam_step(s, st, x, jax.grad(f)(x), maximize=True)

        return jax.lax.fori_loop(0, 2000, body, (x, tune.adam_init(x)))[0]

    x = run(jnp.zeros(4))
    np.testing.assert_allclose(np.asarray(x), np.asarray(c), atol=1e-3)
    # minimization mode goes the other way
    x2, _ = tune.adam_step(s, tune.adam_init(x), jnp.zeros(4), jnp.ones(4), maximize=False)
    assert np.all(np.asarray(x2) < 0)


def test_tuned_yaml_is_a_valid_simulate_config():
    cfg = tune.load_tune_config(
        {"name": "t", "params": ["alpha_x", "kp"], "pushes": {"impulse_Ns": [20.0]}}
    )
    theta = np.array(gradients.design_to_vector(rollout.default_design()))
    theta[6] = 500.0  # above the config's range: clipped to 100
    theta[0] = 0.37
    text = tune.tuned_yaml(cfg, theta, note="test")
    sim = config.load_config(yaml.safe_load(text))
    assert sim.controller.cam_enabled
    assert sim.controller.kp == 100.0
    assert sim.controller.alpha == pytest.approx((0.37, 0.9, 0.9))
    assert set(yaml.safe_load(text)["controller"]) == {
        "cam_enabled",
        "alpha",
        "beta",
        "kp",
        "ql",
        "qp",
        "ka",
        "mu",
    }


@pytest.mark.parametrize(
    ("bad", "field"),
    [
        ({"grad": {"params": ["alpha_q"]}}, "grad.params[0]"),
        ({"grad": {"cam_smoothing": -1.0}}, "grad.cam_smoothing"),
        ({"grad": {"contact_tangents": "exact"}}, "grad.contact_tangents"),
        ({"grad": {"fd_rel_step": 0.5}}, "grad.fd_rel_step"),
        ({"grad": {"smoothing_pairs": -1}}, "grad.smoothing_pairs"),
        ({"grad": {"smoothing_pairs": 1.5}}, "grad.smoothing_pairs"),
        ({"grad": {"smoothing_rel_sigma": 0.0}}, "grad.smoothing_rel_sigma"),
        ({"push": {"impulse_Ns": -1.0}}, "push.impulse_Ns"),
        ({"horizon_s": 0.5, "push": {"start_s": 0.45}}, "push.start_s"),
        ({"grad": {"nope": 1}}, "grad.nope"),
    ],
)
def test_bad_grad_config_names_the_field(bad, field):
    with pytest.raises(config.ConfigError) as e:
        gradients.load_grad_config(bad)
    assert e.value.field == field
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("bad", "field"),
    [
        ({"method": "sgd"}, "method"),
        ({"contact_tangents": "exact"}, "contact_tangents"),
        ({"objective": "max_margin"}, "objective"),
        ({"params": []}, "params"),
        ({"init": {"alpha": 1.5}}, "init.alpha"),
        ({"init": {"cam_enabled": False}}, "init.cam_enabled"),
        ({"adam": {"lr": 0}}, "adam.lr"),
        ({"pushes": {"impulse_Ns": []}}, "pushes.impulse_Ns"),
        ({"istar": {"min_Ns": 50.0, "max_Ns": 40.0}}, "istar.min_Ns"),
        ({"smoothing_pairs": -1}, "smoothing_pairs"),
        ({"smoothing_rel_sigma": 0.6}, "smoothing_rel_sigma"),
    ],
)
def test_bad_tune_config_names_the_field(bad, field):
    with pytest.raises(config.ConfigError) as e:
        tune.load_tune_config(bad)
    assert e.value.field == field


@pytest.mark.parametrize("command", ["grad", "tune"])
def test_bad_config_exits_2_and_writes_nothing(tmp_path, capsys, command):
    bad = tmp_path / "bad.yaml"
    bad.write_text("horizon_s: -1\n")
    out = tmp_path / "out"
    assert cli.main([command, str(bad), "--out", str(out)]) == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert "horizon_s" in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------------------------
# Closed loop: shared simulator and compiled functions


def _loop(margin: str) -> dict:
    sim = rollout.make_simulator(
        rollout.RolloutConfig(
            "double",
            horizon_s=HORIZON,
            cam_enabled=True,
            criteria=metrics.RecoveryCriteria(margin=margin),
        )
    )
    base = rollout.default_params(sim)
    theta = gradients.design_to_vector(rollout.default_design())
    return {
        "sim": sim,
        "base": base,
        "theta": theta,
        "margin": gradients.make_margin_batch(sim, base, chunk=2 * len(FD_NAMES) * B),
        "grad": gradients.make_margin_grad(sim, base, FD_NAMES, wrt_impulse=True),
    }


@pytest.fixture(scope="module")
def loop():
    """The closed loop with the default margin (``reserve``)."""
    return _loop("reserve")


@pytest.fixture(scope="module")
def loop_capture():
    """The closed loop with the capture margin, for the derivative checks at small steps: the
    capture slack is smooth in theta where no phase switches, while the default margin's leg
    torque peak (a max over joints and time) has kinks in theta, one at this file's 16 N s push
    from behind within 5e-5 of the paper's alpha_y (docs/tuning.md), where a difference at a
    1e-4 step measures the kink, not the derivative."""
    return _loop("capture")


@pytest.fixture(scope="module")
def ad_fd(loop_capture):
    """Forward-mode gradient and central differences on B pushes (recovered, CAM active)."""
    loop = loop_capture
    # Sagittal pushes: the y-axis CAM activates at 16 N s (lateral ones do not: every CAM
    # derivative is exactly 0 there, AD and FD alike; docs/tuning.md).
    directions = np.array([0.0, 180.0])
    impulses = np.full(B, IMPULSE)
    pushes = _pushes(impulses, directions)
    g = jax.tree.map(np.asarray, loop["grad"](loop["theta"], pushes))
    fd = gradients.fd_gradient(loop["margin"], loop["theta"], pushes, FD_NAMES, FD_REL)
    return g, fd, directions


def test_ad_matches_central_differences(ad_fd):
    g, fd, directions = ad_fd
    assert np.all(g.recovered) and np.all(g.margin > 0)
    ad = g.dtheta
    assert np.all(np.isfinite(ad))
    cos = np.sum(ad * fd, 1) / (np.linalg.norm(ad, axis=1) * np.linalg.norm(fd, axis=1))
    rel = np.linalg.norm(ad - fd, axis=1) / np.linalg.norm(fd, axis=1)
    report = {float(d): (float(c), float(r)) for d, c, r in zip(directions, cos, rel, strict=True)}
    _report(
        "ad_fd",
        {
            "directions_deg": directions.tolist(),
            "impulse_Ns": IMPULSE,
            "margin": g.margin.tolist(),
            "cosine": cos.tolist(),
            "rel_err": rel.tolist(),
            "ad": ad.tolist(),
            "fd": fd.tolist(),
            "names": list(FD_NAMES),
            "fd_rel_step": FD_REL,
        },
    )
    assert np.all(cos >= 0.95), report
    assert np.all(rel <= 0.10), report
    # the gradient is not trivially zero: the CAM parameters matter at these pushes
    assert np.all(np.linalg.norm(ad, axis=1) > 0)
    # a larger push lowers the margin
    assert np.all(g.dimpulse < 0)


# A push whose phase 1 starts inside the tuner's step: 10 N s from behind peaks at 0.886 of
# the ankle-torque limit here, so with alpha_y = 0.885 and the relative step 0.01 of
# `cam-push grad --fd`, phase 1 starts at alpha_y - h and not at alpha_y + h. The second push
# (12 N s, peak 1.07) is inside phase 1 over the whole step (its end moves with alpha_y).
SWITCH_ALPHA = 0.885
SWITCH_IMPULSES = (10.0, 12.0)  # N s, from behind


def test_gradient_at_a_phase_1_start_inside_the_step(loop_capture):
    """At the tuner's step (h = 0.01 relative), where the y-axis phase 1 starts inside the step:
    the margin is continuous across the start, and the exact forward-mode derivative agrees with
    the central difference as the acceptance counts it (25 % or 0.02); inside phase 1 it agrees
    within 25 %."""
    loop = loop_capture
    i = gradients.NAMES.index("alpha_y")
    theta = np.asarray(loop["theta"]).copy()
    theta[i] = SWITCH_ALPHA
    h = 0.01 * SWITCH_ALPHA
    offsets = np.array([h, 2 * h, -h, -2 * h, h, -h])  # 6 designs x 2 pushes: the chunk of 12
    thetas = np.repeat(theta[None], 12, axis=0)
    thetas[:, i] += np.repeat(offsets, 2)
    pushes = _pushes(np.tile(SWITCH_IMPULSES, 6), np.zeros(12))
    m, rec = loop["margin"](jnp.asarray(thetas), pushes)
    assert np.all(rec)
    m = m.reshape(6, 2)  # (design, push)
    # 12 N s: above the start alpha_y has no effect at all (no phase 1), below it acts
    assert m[0, 0] == pytest.approx(m[1, 0], abs=1e-12), m[:, 0]
    assert abs(m[2, 0] - m[3, 0]) > 1e-9, m[:, 0]
    # 14 N s: phase 1 at every design of the step
    assert abs(m[0, 1] - m[1, 1]) > 1e-9, m[:, 1]
    # no jump at the start: across the step the margin moves less than a 0.01 N s larger push
    g = jax.tree.map(np.asarray, loop["grad"](jnp.asarray(theta), _pushes(SWITCH_IMPULSES, [0, 0])))
    assert abs(m[0, 0] - m[2, 0]) <= 0.01 * abs(g.dimpulse[0]), (m[:, 0], g.dimpulse)
    fd = (m[0] - m[2]) / (2 * h)  # central differences, (2,)
    ad = g.dtheta[:, FD_NAMES.index("alpha_y")]
    _report("phase_switch", {"alpha_y": SWITCH_ALPHA, "h": h, "ad": ad.tolist(), "fd": fd.tolist()})
    assert np.all(gradients.ad_agrees(ad, fd, 0.25, 0.02)), (ad, fd)  # the acceptance count
    assert abs(ad[1] - fd[1]) <= 0.25 * abs(fd[1]), (ad, fd)
    assert ad[0] == pytest.approx(0.0, abs=1e-3) and fd[0] == pytest.approx(0.0, abs=1e-3)


def test_margin_falls_with_the_impulse_from_standing_to_the_boundary(loop):
    """The default margin measures the distance to falling: it decreases strictly along the
    impulse (sagittal and lateral) and has used at least a quarter of its range at half the
    largest impulse here (the 0-step capture point moves by I / (m omega), the leg torques
    grow with the push)."""
    impulses = np.array([0.0, 6.0, 12.0, 18.0, 24.0])
    n = len(impulses)
    pushes = _pushes(np.tile(impulses, 2), np.repeat([0.0, 90.0], n))
    m, rec = loop["margin"](loop["theta"], pushes)
    m = m.reshape(2, n)
    assert np.all(rec) and np.all(m > 0)
    assert np.all(np.diff(m, axis=1) < 0), m
    assert m[0, 2] <= 0.75 * m[0, 0], m  # from behind: 12 of the 24 N s


def test_smoothed_gradient_is_the_mean_over_jittered_designs():
    """``GradSmoothing`` on an exact gradient with a kink: the mean of the exact gradients at
    theta +- sigma eps_j (antithetic, the same draws on every call), the margin and verdict
    those at theta; across a kink it tends to the secant the exact derivative misses."""
    names = ("alpha_y", "kp")
    idx = [gradients.NAMES.index(n) for n in names]
    c = np.array([0.9005, 1.0])  # the kink of |alpha_y - c0| lies inside the jitter

    def exact(theta, pushes):  # margin 1 - |alpha_y - c0| - (kp - c1)^2, per push
        th = jnp.asarray(theta)[jnp.array(idx)]
        m = 1.0 - jnp.abs(th[0] - c[0]) - (th[1] - c[1]) ** 2
        g = jnp.stack([-jnp.sign(th[0] - c[0]), -2.0 * (th[1] - c[1])])
        b = pushes.shape[0]
        return gradients.MarginGrad(
            margin=jnp.full(b, m),
            dtheta=jnp.broadcast_to(g, (b, 2)),
            dimpulse=jnp.full(b, -0.03),
            recovered=jnp.full(b, m > 0),
        )

    theta = gradients.design_to_vector(rollout.default_design())
    sm = gradients.GradSmoothing(pairs=64, rel_sigma=0.01, seed=3)
    got = gradients.smooth_gradient(exact, names, sm)(theta, jnp.zeros(2))
    jit = sm.jitter(2)
    assert jit.shape == (129, 2) and np.all(jit[0] == 0)
    np.testing.assert_array_equal(jit[1:65], -jit[65:])
    np.testing.assert_array_equal(
        jit, gradients.GradSmoothing(pairs=64, rel_sigma=0.01, seed=3).jitter(2)
    )
    sigma = 0.01 * np.maximum(np.abs(np.asarray(theta)[idx]), 0.1)
    pts = np.asarray(theta)[idx] + jit[1:] * sigma
    want = np.mean(np.stack([-np.sign(pts[:, 0] - c[0]), -2 * (pts[:, 1] - c[1])], 1), 0)
    np.testing.assert_allclose(np.asarray(got.dtheta[0]), want, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(got.margin), 1 - abs(0.9 - c[0]), rtol=1e-12)
    assert np.all(np.asarray(got.recovered))
    np.testing.assert_allclose(np.asarray(got.dimpulse), -0.03)
    # Exact: +1 (alpha_y below the kink). The central difference over +-0.009 sees the kink
    # (secant 0.11); the smoothed gradient, a Gaussian-weighted secant, is between them.
    h = 0.009
    secant = (abs(0.9 - h - c[0]) - abs(0.9 + h - c[0])) / (2 * h)
    assert float(got.dtheta[0, 0]) < 0.5 and abs(float(got.dtheta[0, 0]) - secant) < 0.3
    with pytest.raises(ValueError, match="pairs"):
        gradients.GradSmoothing(pairs=-1)


def test_grad_cli_writes_gradient_json(tmp_path):
    cfg = {
        "name": "g",
        "horizon_s": HORIZON,
        "push": {"start_s": START, "impulse_Ns": 12.0, "direction_deg": 0.0},
        "controller": {"cam_enabled": True},
        "grad": {"params": ["alpha_y", "kp"]},
    }
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    assert cli.main(["grad", str(path), "--out", str(out)]) == 0
    rep = json.loads((out / "gradient.json").read_text())
    assert rep["margin"] > 0
    for n in ("alpha_y", "kp", "impulse_Ns"):
        assert np.isfinite(rep[n]["ad"])
    assert rep["impulse_Ns"]["ad"] < 0  # a larger push lowers the margin
    assert rep["meta"]["smoothing"] is None
    # grad.smoothing_pairs: GradSmoothing's mean over jittered designs; the margin stays theta's
    cfg["grad"] |= {"smoothing_pairs": 1, "smoothing_rel_sigma": 0.05}
    path.write_text(yaml.safe_dump(cfg))
    assert cli.main(["grad", str(path), "--out", str(tmp_path / "smooth")]) == 0
    sm = json.loads((tmp_path / "smooth" / "gradient.json").read_text())
    assert sm["meta"]["smoothing"] == {"pairs": 1, "rel_sigma": 0.05, "seed": 0}
    assert sm["margin"] == rep["margin"]
    for n in ("alpha_y", "kp"):
        assert np.isfinite(sm[n]["ad"]) and sm[n]["ad"] != rep[n]["ad"]


def test_tune_quick_config_runs_and_writes_outputs(tmp_path):
    """configs/tune_quick.yaml: 2 pushes, 3 parameters, two Adam steps, through the CLI."""
    cfg = tune.load_tune_config("configs/tune_quick.yaml")
    b = len(cfg.pushes.directions_deg) * len(cfg.pushes.impulse_Ns)
    out = tmp_path / "out"
    assert cli.main(["tune", "configs/tune_quick.yaml", "--out", str(out)]) == 0
    hist = pd.read_parquet(out / "history.parquet")
    assert list(hist.iteration) == [0, 1]
    for col in ("objective", "grad_norm", "rollouts", "tangents", "cost", *gradients.NAMES):
        assert col in hist and np.all(np.isfinite(hist[col]))
    assert hist.grad_norm.iloc[0] > 0
    k = len(cfg.params)
    assert hist.rollouts.iloc[-1] == 2 * b and hist.tangents.iloc[-1] == 2 * b * (k + 1)
    # the first Adam step moves the tuned parameters (by about lr in u where the gradient is not 0)
    names = list(cfg.params)
    assert np.any(hist[names].iloc[1].to_numpy() != hist[names].iloc[0].to_numpy())
    untuned = [n for n in gradients.NAMES if n not in names]
    assert np.all(hist[untuned].iloc[1].to_numpy() == hist[untuned].iloc[0].to_numpy())
    tuned = config.load_config(out / "tuned.yaml")
    assert tuned.controller.cam_enabled
    assert (out / "convergence.png").stat().st_size > 0
    # The same command again resumes from the checkpoint: nothing left to run, same history.
    assert tune.load_checkpoint(out / tune.CHECKPOINT).iteration == 1
    assert cli.main(["tune", "configs/tune_quick.yaml", "--out", str(out)]) == 0
    again = pd.read_parquet(out / "history.parquet")
    pd.testing.assert_frame_equal(again, hist, check_exact=True)


def test_tune_with_randomized_smoothing_counts_its_gradient_calls(tmp_path):
    """smoothing_pairs = 1: each gradient is 3 exact calls (theta and one antithetic pair), and
    the budget counts them; the step still moves the tuned parameters."""
    cfg = tune.load_tune_config("configs/tune_quick.yaml")
    b = len(cfg.pushes.directions_deg) * len(cfg.pushes.impulse_Ns)
    k = len(cfg.params)
    out = tmp_path / "out"
    args = ["--set", "iterations=2", "--set", "smoothing_pairs=1", "--out", str(out)]
    assert cli.main(["tune", "configs/tune_quick.yaml", *args]) == 0
    hist = pd.read_parquet(out / "history.parquet")
    assert hist.rollouts.iloc[-1] == 2 * 3 * b
    assert hist.tangents.iloc[-1] == 2 * 3 * b * (k + 1)
    assert np.all(np.isfinite(hist.grad_norm)) and hist.grad_norm.iloc[0] > 0
    names = list(cfg.params)
    assert np.any(hist[names].iloc[1].to_numpy() != hist[names].iloc[0].to_numpy())


# ---------------------------------------------------------------------------------------------
# I* search and the IFT boundary gradient on a synthetic margin (exact answers, no rollout)


def _synthetic(theta_slope=5.0):
    """m(theta, I) = I*(theta, direction) - I with I* = 20 + slope theta_0 + direction / 90:
    recovered iff m >= 0, dm/dI = -1, dI*/dtheta_0 = slope."""

    def istar(theta, pushes):
        th = np.asarray(theta)
        th0 = th[..., 0] if th.ndim == 2 else th[0]
        return 20.0 + theta_slope * th0 + np.asarray(pushes.direction_deg) / 90.0

    def margin_batch(theta, pushes):
        m = istar(theta, pushes) - np.asarray(pushes.impulse_Ns)
        return m, m >= 0

    def margin_grad(theta, pushes):
        b = len(pushes.impulse_Ns)
        m, r = margin_batch(theta, pushes)
        return gradients.MarginGrad(
            margin=m, dtheta=np.full((b, 1), theta_slope), dimpulse=-np.ones(b), recovered=r
        )

    return istar, margin_batch, margin_grad


@pytest.mark.parametrize("points", [1, 3])
def test_bisect_istar_brackets_a_synthetic_boundary(points):
    istar, mb, _ = _synthetic()
    theta = np.full(11, 0.5)
    # the last two directions put I* above / below the range
    pushes = _pushes(np.zeros(5), [0.0, 90.0, 270.0, 6000.0, -3000.0])
    br = gradients.bisect_istar(mb, theta, pushes, 0.0, 64.0, rounds=6, points=points)
    np.testing.assert_array_equal(br.status, [0, 0, 0, 2, 1])
    truth = istar(theta, pushes)
    ok = br.status == 0
    assert np.all((br.lo[ok] <= truth[ok]) & (truth[ok] < br.hi[ok]))
    np.testing.assert_allclose(br.hi[ok] - br.lo[ok], 64.0 / (points + 1) ** 6)
    np.testing.assert_allclose(br.lo[~ok], 0.0)  # out of range: the brackets stay put
    np.testing.assert_allclose(br.hi[~ok], 64.0)
    assert br.rollouts == 5 * (2 + 6 * points)  # the ends in round 1, then points per round


def test_boundary_gradient_is_the_implicit_function_derivative():
    _, mb, mg = _synthetic(theta_slope=5.0)
    theta = np.full(11, 0.5)
    pushes = _pushes(np.zeros(3), [0.0, 180.0, -3000.0])
    bg = gradients.boundary_gradient(mb, mg, theta, pushes, 0.0, 64.0, rounds=10, points=1)
    np.testing.assert_array_equal(bg.status, [0, 0, 1])
    # dI*/dtheta = -(dm/dtheta) / (dm/dI) = -5 / -1; nothing below range
    np.testing.assert_allclose(bg.dtheta[:, 0], [5.0, 5.0, 0.0])
    assert np.isnan(bg.istar[2]) and np.all(np.isfinite(bg.istar[:2]))
    np.testing.assert_allclose(bg.istar[:2], [22.5, 24.5], atol=64.0 / 2**10)
    assert bg.tangents == 3 * 2 and bg.rollouts == 3 * (2 + 10) + 3
    # a non-negative dm/dI (no regular crossing) gives no gradient rather than a division by ~0
    _, mb2, mg2 = _synthetic()

    def flat(theta, pushes):
        g = mg2(theta, pushes)
        return g._replace(dimpulse=np.zeros_like(g.dimpulse))

    bg2 = gradients.boundary_gradient(mb2, flat, theta, pushes, 0.0, 64.0, rounds=4)
    np.testing.assert_array_equal(bg2.dtheta, 0.0)


# ---------------------------------------------------------------------------------------------
# Checkpoint and resume (a synthetic objective: what ``tune`` needs of a Tuner, no rollout)


class _FakeTuner:
    """A concave quadratic in the tuned theta whose optimum moves with the push draws, so that
    a resumed run matches only if it restores the random state too."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.dtype = jnp.float64
        self.idx = np.array([gradients.NAMES.index(n) for n in cfg.params], int)
        self.last_istar = None

    def pushes(self, rng):
        return rng.uniform(-1.0, 1.0, 4)

    def evaluate(self, theta, pushes, with_grad):
        target = 0.6 + 0.05 * float(np.mean(pushes))
        d = np.asarray(theta)[self.idx] - target
        grad = -2.0 * d if with_grad else None
        n = len(pushes)
        return tune.Evaluation(-float(d @ d), grad, np.zeros(n), n, n * len(self.idx) * with_grad)

    def evaluate_many(self, thetas, pushes):
        return [self.evaluate(t, pushes, False) for t in thetas]


class _Stop(Exception):
    pass


@pytest.mark.parametrize("method", ["adam", "random"])
def test_resume_from_a_checkpoint_gives_the_uninterrupted_history(tmp_path, method):
    cfg = tune.load_tune_config(
        {
            "method": method,
            "iterations": 6,
            "params": ["alpha_y", "kp"],
            "random": {"population": 3},
        }
    )
    lines = []
    full, u_full = tune.tune(cfg, log=lines.append, tuner=_FakeTuner(cfg))
    assert len(full) == 6 and full.objective.iloc[-1] > full.objective.iloc[0]
    # the progress line: the gradient's norm (Adam), the best candidate (random search)
    what = "|grad| " if method == "adam" else "best of 4 candidates "
    assert sum(line.startswith("iter ") and what in line for line in lines) == 6
    path = tmp_path / "checkpoint.npz"

    def crash_after_2(hist, u, ck):
        tune.save_checkpoint(path, ck)
        if ck.iteration == 2:
            raise _Stop

    with pytest.raises(_Stop):
        tune.tune(cfg, log=lambda _: None, on_iteration=crash_after_2, tuner=_FakeTuner(cfg))
    ck = tune.load_checkpoint(path)
    assert ck.iteration == 2 and ck.config_hash == tune.tune_config_hash(cfg)
    seen = []
    res, u_res = tune.tune(
        cfg,
        log=lambda _: None,
        on_iteration=lambda h, u, c: seen.append(c.iteration),
        resume=ck,
        tuner=_FakeTuner(cfg),
    )
    assert seen == [3, 4, 5]
    np.testing.assert_array_equal(u_res, u_full)
    cols = [c for c in full.columns if c != "seconds"]
    pd.testing.assert_frame_equal(res[cols], full[cols], check_exact=True)
    assert (np.diff(res.seconds) >= 0).all()  # the clock continues from the checkpoint


def test_tune_refuses_a_dir_of_another_run(tmp_path, capsys):
    """A DIR holding another config's checkpoint: one line, exit 2, nothing written; --fresh
    discards it."""
    out = tmp_path / "out"
    out.mkdir()
    cfg = tune.load_tune_config({"iterations": 1})
    ck = tune.TuneCheckpoint(
        config_hash="0" * 16,
        iteration=0,
        u=np.zeros(gradients.N_THETA),
        adam=tune.AdamState(m=np.zeros(1), v=np.zeros(1), t=np.zeros((), np.int32)),
        rng_state=np.random.default_rng(0).bit_generator.state,
        rollouts=1.0,
        tangents=0.0,
        seconds=1.0,
        last_istar=None,
        history=pd.DataFrame({"iteration": [0], "objective": [0.5]}),
    )
    tune.save_checkpoint(out / tune.CHECKPOINT, ck)
    back = tune.load_checkpoint(out / tune.CHECKPOINT)
    assert back.rng_state == ck.rng_state and back.history.equals(ck.history)
    assert tune.tune_config_hash(cfg) != ck.config_hash
    p = tmp_path / "t.yaml"
    p.write_text("iterations: 1\n")
    assert cli.main(["tune", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].count("--out") == 1 and "--fresh" in err[0], err
    assert sorted(x.name for x in out.iterdir()) == [tune.CHECKPOINT]


@pytest.mark.parametrize(
    ("method", "objective", "per_push_batch"),
    [("adam", "softmin_margin", 1), ("random", "softmin_margin", 4), ("adam", "softmin_istar", 7)],
)
def test_tuner_primal_chunk_is_one_iteration(monkeypatch, method, objective, per_push_batch):
    """One device call per iteration: a random-search iteration's candidates x pushes (here
    1 + 3 candidates), a softmin_istar search round (5 points + 2 end checks), else the pushes."""
    seen = {}

    def fake_batch(sim, base, chunk=0):
        seen["chunk"] = chunk
        return None

    monkeypatch.setattr(tune, "make_margin_batch", fake_batch)
    monkeypatch.setattr(tune, "make_margin_grad", lambda *a, **k: None)
    cfg = tune.load_tune_config(
        {
            "method": method,
            "objective": objective,
            "random": {"population": 3},
            "istar": {"points": 5},
        }
    )
    tuner = tune.Tuner(cfg)
    n_dirs = len(cfg.pushes.directions_deg)
    n = n_dirs if objective == "softmin_istar" else n_dirs * len(cfg.pushes.impulse_Ns)
    assert tuner.batch == n
    assert seen["chunk"] == n * per_push_batch


def _checkpoint(cfg, provenance=None) -> tune.TuneCheckpoint:
    return tune.TuneCheckpoint(
        config_hash=tune.tune_config_hash(cfg),
        iteration=0,
        u=np.zeros(gradients.N_THETA),
        adam=tune.AdamState(m=np.zeros(1), v=np.zeros(1), t=np.zeros((), np.int32)),
        rng_state=np.random.default_rng(0).bit_generator.state,
        rollouts=1.0,
        tangents=0.0,
        seconds=1.0,
        last_istar=None,
        history=pd.DataFrame({"iteration": [0], "objective": [0.5]}),
        provenance=provenance,
    )


@pytest.mark.parametrize("recorded", ["none", "other commit"])
def test_tune_refuses_to_resume_iterations_of_other_code(tmp_path, capsys, recorded):
    """The same config's checkpoint, written by other code (or by code that recorded no
    provenance): one line that says how to proceed, exit 2, nothing run."""
    from cam_push.studies import provenance

    p = tmp_path / "t.yaml"
    p.write_text("iterations: 1\n")
    cfg = tune.load_tune_config(p)
    rec = provenance.record()
    rec = None if recorded == "none" else rec | {"code": rec["code"] | {"commit": "e" * 40}}
    out = tmp_path / "out"
    out.mkdir()
    tune.save_checkpoint(out / tune.CHECKPOINT, _checkpoint(cfg, rec))
    assert tune.load_checkpoint(out / tune.CHECKPOINT).provenance == rec
    assert cli.main(["tune", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "1 iterations computed by other code" in err[0], err
    assert "--fresh" in err[0]
    assert sorted(x.name for x in out.iterdir()) == [tune.CHECKPOINT]


def test_an_interrupted_tuning_run_records_it(tmp_path, capsys, monkeypatch):
    p = tmp_path / "t.yaml"
    p.write_text("iterations: 1\n")

    def stopped(cfg, log, on_iteration, resume):
        raise KeyboardInterrupt  # Ctrl-C during the first iteration

    monkeypatch.setattr(tune, "tune", stopped)
    out = tmp_path / "out"
    assert cli.main(["tune", str(p), "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "cam-push: interrupted (SIGINT); rerun the same command to resume"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "interrupted" and meta["provenance"]["code"]["source_digest"]
    assert not (out / ".cam-push.lock").exists()
