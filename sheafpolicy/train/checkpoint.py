"""Checkpoint directories: safetensors for tensors, JSON for everything else, a manifest last.

Layout of one checkpoint (``RUN_DIR/checkpoints/step_000500/``)::

    <group>.safetensors   one file per tensor group (``model``, ``ema``, ``optimizer``)
    state.json            config, step, scalars, RNG states, ... (plain JSON)
    manifest.json         {"format": 1, "files": {name: {"bytes": n, "sha256": hex}}}

The files are written into a temporary sibling directory, the manifest is written last, and
the directory is committed with one ``os.replace``; a crash leaves either the previous
checkpoint or the new complete one. Files and directories get the permissions the umask gives
(``0o666`` / ``0o777`` masked), as ``open`` and ``mkdir`` would, not ``tempfile``'s private 0600/0700. Loading checks every file's size and SHA-256 against the
manifest before reading it and never unpickles anything (``safetensors`` + ``json`` only), so
a truncated or corrupted checkpoint raises :class:`CheckpointError` instead of loading part.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes

__all__ = [
    "CheckpointError",
    "atomic_write_bytes",
    "atomic_write_text",
    "update_json",
    "checkpoint_dir",
    "checkpoint_identity",
    "current_umask",
    "list_checkpoints",
    "latest_checkpoint",
    "load_checkpoint",
    "load_state",
    "require_state",
    "save_checkpoint",
]

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
STATE = "state.json"
_STEP_DIR = re.compile(r"^step_(\d+)$")


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete, truncated or corrupted."""


def current_umask() -> int:
    """The process's umask (read without changing it where ``/proc`` tells it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def update_json(path: Path, update: Callable[[Any], Any], empty: Any) -> Any:
    """Read-modify-write of the JSON file ``path`` by several processes: under its lock
    (``<path>.lock``, waiting for the writer that holds it), ``update`` maps the file's content
    (``empty`` where there is no file) to the new content, written atomically and returned."""
    from filelock import FileLock

    from sheafpolicy.data.lock import store_lock_file

    with FileLock(store_lock_file(path)):
        new = update(json.loads(path.read_text()) if path.is_file() else empty)
        atomic_write_text(path, json.dumps(new, indent=1) + "\n")
    return new


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def checkpoint_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}"


def save_checkpoint(directory: str | Path, tensors: dict[str, dict[str, torch.Tensor]], state: dict[str, Any]) -> Path:
    """Write a checkpoint directory atomically.

    tensors: ``{group: {name: tensor}}``, each group one safetensors file; state: JSON-able.
    """
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory.parent))
    try:
        tmp.chmod(0o777 & ~current_umask())
        files: dict[str, bytes] = {}
        for group, group_tensors in tensors.items():
            if not re.fullmatch(r"[A-Za-z0-9_]+", group):
                raise ValueError(f"tensor group name {group!r} must be alphanumeric")
            # clone: safetensors refuses views and tensors that share storage (tied weights)
            plain = {name: t.detach().cpu().contiguous().clone() for name, t in group_tensors.items()}
            files[f"{group}.safetensors"] = save_safetensors_bytes(plain)
        files[STATE] = (json.dumps(state, indent=1, sort_keys=True) + "\n").encode("utf-8")
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)
        manifest = {
            "format": FORMAT_VERSION,
            "files": {name: {"bytes": len(data), "sha256": _sha256(data)} for name, data in files.items()},
        }
        atomic_write_text(tmp / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        _fsync_dir(tmp)
        old = None
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
            os.replace(directory, old)
        os.replace(tmp, directory)
        _fsync_dir(directory.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def _read_verified(directory: Path, name: str, entry: dict[str, Any]) -> bytes:
    path = directory / name
    if not path.is_file():
        raise CheckpointError(f"checkpoint {directory}: file {name} listed in the manifest is missing")
    data = path.read_bytes()
    if len(data) != entry["bytes"]:
        raise CheckpointError(
            f"checkpoint {directory}: {name} is truncated or changed ({len(data)} bytes, the manifest says {entry['bytes']})"
        )
    if _sha256(data) != entry["sha256"]:
        raise CheckpointError(f"checkpoint {directory}: {name} is corrupted (SHA-256 does not match the manifest)")
    return data


def _read_manifest(directory: Path) -> dict[str, dict[str, Any]]:
    """The manifest's ``files``, checked: plain file names, each ``{"bytes": int, "sha256": str}``."""
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"checkpoint {directory}: unreadable {MANIFEST}: {exc}") from None
    expected = '{"format": 1, "files": {name: {"bytes": n, "sha256": hex}}}'
    if not isinstance(manifest, dict) or "format" not in manifest or not isinstance(manifest.get("files"), dict):
        raise CheckpointError(f"checkpoint {directory}: malformed {MANIFEST}: expected {expected}")
    if manifest["format"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {directory}: format {manifest['format']!r}, this code reads format {FORMAT_VERSION}")
    files = manifest["files"]
    for name, entry in files.items():
        if not isinstance(name, str) or name != Path(name).name or name.startswith("."):
            raise CheckpointError(f"checkpoint {directory}: {MANIFEST} lists {name!r}, not a file name in the checkpoint")
        if not (isinstance(entry, dict) and type(entry.get("bytes")) is int and isinstance(entry.get("sha256"), str)):
            raise CheckpointError(f"checkpoint {directory}: malformed {MANIFEST} entry for {name}: expected {{\"bytes\": n, \"sha256\": hex}}")
    if STATE not in files:
        raise CheckpointError(f"checkpoint {directory}: the manifest lists no {STATE}")
    return files


def load_checkpoint(directory: str | Path) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, Any]]:
    """Verify and read a checkpoint; returns ``(tensors by group, state)``."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint directory not found: {directory}")
    if not (directory / MANIFEST).is_file():
        raise CheckpointError(f"checkpoint {directory} is incomplete: no {MANIFEST} (it is written last)")
    tensors: dict[str, dict[str, torch.Tensor]] = {}
    state: dict[str, Any] = {}
    for name, entry in _read_manifest(directory).items():
        data = _read_verified(directory, name, entry)
        try:
            if name == STATE:
                state = json.loads(data.decode("utf-8"))
                if not isinstance(state, dict):
                    raise ValueError("the top level is not a mapping")
            elif name.endswith(".safetensors"):
                tensors[name.removesuffix(".safetensors")] = load_safetensors_bytes(data)
            else:
                raise CheckpointError(f"checkpoint {directory}: unexpected file {name} in the manifest")
        except CheckpointError:
            raise
        except Exception as exc:  # json / safetensors parse errors of a file whose hash matches
            raise CheckpointError(f"checkpoint {directory}: cannot parse {name}: {exc}") from None
    return tensors, state


def load_state(directory: str | Path) -> dict[str, Any]:
    """Only ``state.json`` of a checkpoint, verified against the manifest (no tensors read)."""
    directory = Path(directory)
    if not (directory / MANIFEST).is_file():
        raise CheckpointError(f"checkpoint {directory} is incomplete: no {MANIFEST} (it is written last)")
    data = _read_verified(directory, STATE, _read_manifest(directory)[STATE])
    try:
        state = json.loads(data.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"checkpoint {directory}: cannot parse {STATE}: {exc}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {directory}: {STATE} is not a mapping")
    return state


def checkpoint_identity(directory: str | Path) -> dict[str, str]:
    """``{"checkpoint": "step_00000500", "manifest_sha256": hex}``: which weights a result came from
    (the manifest holds every file's SHA-256, so its own hash names the whole checkpoint)."""
    directory = Path(directory)
    return {"checkpoint": directory.name, "manifest_sha256": _sha256((directory / MANIFEST).read_bytes())}


def require_state(directory: str | Path, state: dict[str, Any], *keys: str) -> None:
    """Raise :class:`CheckpointError` unless the checkpoint's state holds every one of ``keys``."""
    missing = [k for k in keys if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {directory}: state.json lacks {', '.join(missing)} (not written by sheafpolicy train?)")


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """Committed checkpoint directories of a run, oldest first, as ``(step, path)``."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    found = []
    for path in root.iterdir():
        match = _STEP_DIR.match(path.name)
        if match and path.is_dir():
            found.append((int(match.group(1)), path))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path:
    """The newest checkpoint of a run (a run directory or a checkpoint directory itself)."""
    run_dir = Path(run_dir)
    if (run_dir / MANIFEST).is_file():
        return run_dir
    found = list_checkpoints(run_dir)
    if not found:
        raise CheckpointError(f"no checkpoint in {run_dir} (expected {run_dir}/checkpoints/step_*/)")
    return found[-1][1]
