"""What computed a result: the code version, the library versions, the precision and the device.

Every command that writes results records ``record()`` beside them (``summary.json``,
``meta.json``, the sweep's chunk and result files, the tuning checkpoint), so a result says
which code computed it:

* ``code``: the package version and, when the package is imported from a git checkout, the
  commit and whether the package's files differ from it (``dirty``); ``source_digest`` is a
  hash of the package's own files (Python sources and the model), which names the code
  exactly with or without git.
* ``versions``: JAX, jaxlib, MuJoCo, MJX, NumPy, pandas.
* ``precision``: ``float64`` or ``float32`` (``jax_enable_x64``) and the default matmul
  precision.
* ``device``: the first JAX device and its kind (``cpu``, ``NVIDIA H100 80GB HBM3``), the
  number of local devices, and whether GPU programs ran with XLA's deterministic ops.

``key(record)`` is the part that must match before stored rows may stand beside new ones:
the code (commit, dirty flag, digest, package version), the library versions and the
precision. The device is recorded but not part of the key: a chunk computed on another card
agrees to round-off, and ``--backend ray`` runs chunks on workers the driver does not see.
``difference(old, new)`` says in a few words what differs.
"""

from __future__ import annotations

import functools
import hashlib
import platform
import subprocess
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = [
    "LIBRARIES",
    "code_version",
    "device",
    "difference",
    "key",
    "precision",
    "record",
    "short",
]

# The libraries whose versions a result records (distribution names).
LIBRARIES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "pandas")

_PACKAGE_DIR = Path(__file__).resolve().parents[1]  # cam_push/


def _git(*args: str) -> str | None:
    """``git -C <package dir> ARGS`` stripped, or None when git or the checkout is missing."""
    try:
        r = subprocess.run(
            ["git", "-C", str(_PACKAGE_DIR), *args],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _source_files() -> list[Path]:
    """The package's own files that decide what it computes: Python sources and assets."""
    files = [p for p in _PACKAGE_DIR.rglob("*.py") if "__pycache__" not in p.parts]
    files += [p for p in (_PACKAGE_DIR / "robot" / "assets").rglob("*") if p.is_file()]
    return sorted(files)


def source_digest() -> str:
    """sha256 (16 hex digits) over the package files' relative paths and contents."""
    h = hashlib.sha256()
    for p in _source_files():
        h.update(p.relative_to(_PACKAGE_DIR).as_posix().encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


@functools.cache
def _git_state() -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout the package is imported from; (None, None) when it is
    not imported from a git checkout that tracks it (e.g. installed into site-packages)."""
    if _git("ls-files", "--error-unmatch", "__init__.py") is None:
        return None, None
    commit = _git("rev-parse", "HEAD")
    if not commit:
        return None, None
    status = _git("status", "--porcelain", "--untracked-files=normal", "--", ".")
    return commit, (bool(status) if status is not None else None)


def code_version() -> dict[str, Any]:
    """``{package_version, commit, dirty, source_digest}`` of the running package.

    ``commit`` and ``dirty`` are None outside a git checkout. The commit and dirty flag are
    read once per process (a process runs one version of the code); the digest is read on
    every call (cheap: the package is well under a megabyte).
    """
    from cam_push import __version__

    commit, dirty = _git_state()
    return {
        "package_version": __version__,
        "commit": commit,
        "dirty": dirty,
        "source_digest": source_digest(),
    }


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for p in LIBRARIES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def precision() -> dict[str, str]:
    """``{dtype, matmul}``: float64 iff x64 is enabled; JAX's default matmul precision."""
    import jax

    return {
        "dtype": "float64" if jax.config.jax_enable_x64 else "float32",
        "matmul": str(jax.config.jax_default_matmul_precision or "default"),
    }


def device() -> dict[str, Any]:
    """``{label, kind, platform, count, xla_gpu_deterministic_ops}`` of this process's first JAX
    device, the number of local devices, and whether XLA_FLAGS turns on deterministic GPU ops
    (``cam_push._device``; a GPU program's results then repeat exactly from one process to the
    next on the same card)."""
    import jax

    from cam_push._device import deterministic, device_label

    d = jax.devices()[0]
    return {
        "label": device_label(),
        "kind": str(getattr(d, "device_kind", "") or d.platform),
        "platform": d.platform,
        "count": len(jax.local_devices()),
        "xla_gpu_deterministic_ops": deterministic(),
    }


def record() -> dict[str, Any]:
    """The provenance of a result computed now, in this process (JSON data)."""
    return {
        "code": code_version(),
        "versions": _versions(),
        "precision": precision(),
        "device": device(),
        "python": platform.python_version(),
    }


def key(rec: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The entries of a ``record()`` that must match for stored results to be reused: the
    code, the library versions and the precision (None for a missing record)."""
    if not rec:
        return None
    return {
        "code": dict(rec.get("code") or {}),
        "versions": dict(rec.get("versions") or {}),
        "precision": dict(rec.get("precision") or {}),
    }


def short(rec: Mapping[str, Any] | None) -> str:
    """The code version in a few characters: ``commit 01fad0c``, ``commit 01fad0c + changes``
    or ``cam-push 0.1.0`` (outside git); ``unknown code`` for a missing record."""
    if not rec:
        return "unknown code"
    c = rec.get("code") or {}
    if c.get("commit"):
        return f"commit {c['commit'][:7]}" + (" + changes" if c.get("dirty") else "")
    return f"cam-push {c.get('package_version', '?')}"


def difference(old: Mapping[str, Any] | None, new: Mapping[str, Any]) -> str | None:
    """What differs between the keys of two records, in a few words (None: they match)."""
    ko, kn = key(old), key(new)
    if ko == kn:
        return None
    if ko is None:
        return f"unknown code (no provenance recorded) vs {short(new)}"
    parts = []
    if ko["code"] != kn["code"]:
        a, b = short(old), short(new)
        if a == b:  # same commit, both with (different) changes: name the digests
            a += f" ({ko['code'].get('source_digest', '?')[:7]})"
            b += f" ({kn['code'].get('source_digest', '?')[:7]})"
        parts.append(f"{a} vs {b}")
    for lib in sorted(set(ko["versions"]) | set(kn["versions"])):
        va, vb = ko["versions"].get(lib), kn["versions"].get(lib)
        if va != vb:
            parts.append(f"{lib} {va} vs {vb}")
    if ko["precision"] != kn["precision"]:
        pa, pb = (f"{p.get('dtype')}/{p.get('matmul')}" for p in (ko["precision"], kn["precision"]))
        parts.append(f"precision {pa} vs {pb}")
    return ", ".join(parts) or "a different record"
