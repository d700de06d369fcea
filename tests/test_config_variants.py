"""The variants of a study's config are ``--set`` commands (configs/README.md): each gives a
valid config, and the config of each variant that used to be its own file is that file's,
setting for setting."""

from __future__ import annotations

import re
import shlex
import subprocess
import warnings
from pathlib import Path

import pytest

from cam_push.studies import config, gradients, region, sweep_config, tune

ROOT = Path(__file__).resolve().parents[1]
CONFIGS_README = ROOT / "configs" / "README.md"

LOADERS = {
    "simulate": config.load_config,
    "region": region.load_region_config,
    "sweep": sweep_config.load_sweep_config,
    "grad": gradients.load_grad_config,
    "tune": tune.load_tune_config,
}

# The commit whose configs/ still held every variant as a file of its own.
SEPARATE_FILES_COMMIT = "919d3ab88b4e102ce1d97fd6798088a57af830a0"
PARAMS_MU = "params=[alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka, mu]"

# File of SEPARATE_FILES_COMMIT -> the command of configs/README.md that gives its config.
FORMER_FILES = {
    "simulate_cam": "cam-push simulate configs/simulate.yaml --set name=exp1_cam "
    "--set controller.cam_enabled=true",
    "grad_check": "python sweeps/grad_check.py configs/grad.yaml --set name=grad_check "
    "--set horizon_s=1.0 --set push.start_s=0.3 --set push.impulse_Ns=16.0 "
    "--set grad.fd_rel_step=1.0e-4",
    "map72_ss": "cam-push region configs/map72_ds.yaml --set name=map72_ss "
    "--set support=single_right",
    "region_bounded": "cam-push region configs/region.yaml --set name=region_bounded "
    "--set controller.l_max=8.0",
    "region_bounded_margin": "cam-push region configs/region.yaml "
    "--set name=region_bounded_margin --set controller.cam_enabled=true "
    "--set controller.l_max=8.0 --set joint_rate_fraction=0.85 --set joint_range_fraction=0.95",
    "region_support_bounded": "cam-push region configs/region_support.yaml "
    "--set name=region_support_bounded --set controller.cam_enabled=true "
    "--set controller.l_max=8.0",
    "region_tune_check_cpu": "cam-push region configs/region_tune_check.yaml "
    "--set name=tune_check_paper_cpu --set batch_size=36",
    "paper_ss": "cam-push sweep configs/paper_ds.yaml --set name=paper_ss "
    "--set support=single_right --set push.impulse_Ns.min=5.0 --set push.impulse_Ns.max=39.5",
    "joint_margin_limits": "cam-push sweep configs/storage_bound_limits.yaml "
    "--set name=joint_margin_limits --set joint_rate_fraction=0.85 "
    "--set joint_range_fraction=0.95 --set batch_size=80 "
    "--set 'push.impulse_Ns=[20.0, 24.0, 28.0, 32.0, 36.0]'",
    "tune_paper_ds_mu": f"cam-push tune configs/tune_paper_ds.yaml --set name=paper_ds_mu "
    f"--set '{PARAMS_MU}'",
    "tune_paper_ds_mu_random": "cam-push tune configs/tune_paper_ds_random.yaml "
    f"--set name=paper_ds_mu_random --set '{PARAMS_MU}' --set budget_rollouts=10944",
    "tune_paper_ds_mu_cpu_random": "cam-push tune configs/tune_paper_ds_mu_cpu.yaml "
    "--set name=paper_ds_mu_cpu_random --set method=random --set iterations=1000 "
    "--set budget_rollouts=448 --set random.population=6",
}


def _documented_commands() -> list[str]:
    """Every command of configs/README.md that names a config and sets something (one per
    line, in backticks)."""
    text = CONFIGS_README.read_text(encoding="utf-8")
    return re.findall(r"`((?:cam-push|python sweeps/\w+\.py) [^`]*--set [^`]*)`", text)


def _load(command: str):
    """The validated config a command runs: its command's loader on the config with the
    command's ``--set`` overrides."""
    words = shlex.split(command)
    if words[0] == "python":  # grad_check.py reads a grad config, tuned_region.py a region one
        kind = {"sweeps/grad_check.py": "grad", "sweeps/tuned_region.py": "region"}[words[1]]
    else:
        kind = words[1]
    rest = words[2:]
    path = next(w for w in rest if w.startswith("configs/"))  # the config that --set changes
    sets = [rest[i + 1] for i, w in enumerate(rest) if w == "--set"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", config.ConfigWarning)
        return LOADERS[kind](config.apply_overrides(ROOT / path, sets))


# Settings of a study changed after SEPARATE_FILES_COMMIT (CHANGELOG.md): its former file with
# these overrides is the config its variant gives now.
CHANGED_SINCE = {
    "tune_paper_ds_mu": ["pushes.impulse_Ns=[24.0, 26.0, 28.0]"],
    "tune_paper_ds_mu_random": ["pushes.impulse_Ns=[24.0, 26.0, 28.0]"],
}


def test_the_readme_lists_every_variant():
    documented = _documented_commands()
    for name, command in FORMER_FILES.items():
        assert command in documented, f"configs/README.md lacks {name}'s command: {command}"


@pytest.mark.parametrize("command", _documented_commands())
def test_every_documented_variant_is_a_valid_config(command):
    _load(command)


def _former_file(name: str) -> str:
    p = subprocess.run(
        ["git", "show", f"{SEPARATE_FILES_COMMIT}:configs/{name}.yaml"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if p.returncode != 0:
        pytest.skip(f"git has no {SEPARATE_FILES_COMMIT}:configs/{name}.yaml here")
    return p.stdout


@pytest.mark.parametrize("name", sorted(FORMER_FILES))
def test_a_variant_is_the_config_its_former_file_held(name):
    """The command's config equals the former file's, every setting (parsed, defaults filled),
    with the settings changed since (``CHANGED_SINCE``)."""
    command = FORMER_FILES[name]
    kind = "grad" if command.startswith("python sweeps/grad_check.py") else command.split()[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", config.ConfigWarning)
        data = config.load_yaml(_former_file(name), name)
        former = LOADERS[kind](config.apply_overrides(data, CHANGED_SINCE.get(name, [])))
    assert _load(command) == former
