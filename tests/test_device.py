"""cam_push._device: XLA's deterministic GPU ops are turned on only where a GPU plugin is
installed, only when asked (the default), and never over the user's own XLA_FLAGS."""

import pytest

from cam_push import _device

FLAG = _device.DETERMINISTIC_FLAG


def _configure(env, gpu):
    return _device.configure_gpu_determinism(env, gpu_present=lambda: gpu)


def test_the_flag_is_added_where_a_gpu_plugin_is_installed():
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    assert _configure(env, gpu=True) is True
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {FLAG}"
    assert _configure(env, gpu=True) is True  # a second call adds nothing
    assert env["XLA_FLAGS"].count("xla_gpu_deterministic_ops") == 1


def test_nothing_changes_without_a_gpu_plugin():
    """CPU processes keep their XLA_FLAGS, hence their programs' compilation-cache keys."""
    env = {}
    assert _configure(env, gpu=False) is False
    assert env == {}


def test_zero_turns_it_off_and_the_users_flag_stands():
    env = {"CAM_PUSH_GPU_DETERMINISTIC": "0"}
    assert _configure(env, gpu=True) is False
    assert "XLA_FLAGS" not in env
    env = {"XLA_FLAGS": "--xla_gpu_deterministic_ops=false"}
    assert _configure(env, gpu=True) is False
    assert env["XLA_FLAGS"] == "--xla_gpu_deterministic_ops=false"


@pytest.mark.parametrize("value", ["yes", "2", "true", ""])
def test_another_value_is_refused(value):
    with pytest.raises(ValueError, match="CAM_PUSH_GPU_DETERMINISTIC: must be 0 or 1"):
        _configure({"CAM_PUSH_GPU_DETERMINISTIC": value}, gpu=True)


@pytest.mark.parametrize(
    "flags, on",
    [
        ("", False),
        (FLAG, True),
        ("--xla_gpu_deterministic_ops", True),
        ("--xla_gpu_deterministic_ops=false", False),
        (f"{FLAG} --xla_gpu_deterministic_ops=false", False),  # the last setting counts
    ],
)
def test_deterministic_reads_the_last_setting(flags, on):
    assert _device.deterministic({"XLA_FLAGS": flags}) is on


@pytest.mark.parametrize(
    "names, found",
    [
        (["jax", "jaxlib", "jaxopt", "mujoco-mjx"], False),
        (["jax", "jax-cuda12-plugin", "jax-cuda12-pjrt"], True),
        (["jax_cuda13_plugin"], True),
        (["jax-rocm7-pjrt"], True),
        (["cuda-python", "nvidia-cuda-runtime-cu12"], False),  # CUDA libraries, no JAX plugin
    ],
)
def test_gpu_plugins_are_recognised_by_distribution_name(names, found):
    assert _device.gpu_plugin_installed(names) is found
