"""A zarr 3 replay buffer in the Diffusion Policy layout.

    data/<key>          [T_total, ...]   every episode's steps, concatenated over time
    meta/episode_ends   int64 [E]        cumulative end index of each complete episode

Keys are ``arm{i}/ego/<name>``, ``arm{i}/action`` and ``con/<name>`` (shared consensus
view) or ``arm{i}/con/<name>`` (local views).  The group's attributes hold the format tag,
the key schema (shape and dtype per key) and whatever the writer adds (task, options,
expert statistics).

Appending writes the data arrays first and ``meta/episode_ends`` last, so a writer killed
midway leaves every complete episode readable: steps past ``episode_ends[-1]`` belong to an
unfinished episode, are ignored by readers and dropped by :meth:`ReplayBuffer.trim`.
Anything else that does not add up (missing keys, wrong dtypes, arrays shorter than the
episodes claim, missing chunks, non-increasing episode ends) raises ``ValueError``.

Every chunk carries a CRC-32C checksum (zarr's ``crc32c`` codec after ``zstd``): a chunk with
flipped bytes is a ``ValueError`` naming the array and chunk when it is read (``array``,
``episode``, and so every ``SequenceDataset``) or by ``open(..., verify=True)``, never wrong
numbers. :meth:`ReplayBuffer.fingerprint` identifies the episodes a reader sees (their count,
a hash of ``episode_ends`` and of the attributes); training stores it in every checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

FORMAT = "sheafpolicy.replay/1"
_UNSET = -1  # fill value of meta/episode_ends: an end whose write never finished
#: zstd as zarr's default, then a checksum of the compressed bytes (verified on every read)
_COMPRESSORS = (ZstdCodec(level=0), Crc32cCodec())


def _chunk_rows(shape: tuple[int, ...], dtype) -> int:
    """Time steps per chunk: about 1 MiB per chunk, at least 16 steps."""
    row = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    return int(max(16, min(4096, (1 << 20) // max(row, 1))))


class ReplayBuffer:
    """Episodes of named arrays in a zarr group (see the module docstring)."""

    def __init__(self, group: zarr.Group, path: Path | None):
        self.group, self.path = group, path
        self.schema = {k: (tuple(v["shape"]), np.dtype(v["dtype"])) for k, v in group.attrs["keys"].items()}

    # -- creating / opening ---------------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike, schema: dict[str, tuple[tuple[int, ...], str]], attrs: dict | None = None):
        """A new empty store at ``path``; ``schema`` maps key -> (per-step shape, dtype)."""
        path = Path(path)
        if path.exists():
            raise ValueError(f"{path} exists already (use --resume to continue it, or remove it)")
        if not schema:
            raise ValueError("schema is empty")
        group = zarr.open_group(str(path), mode="w")
        for key, (shape, dtype) in schema.items():
            shape = tuple(int(s) for s in shape)
            group.create_array(f"data/{key}", shape=(0, *shape), chunks=(_chunk_rows(shape, dtype), *shape),
                               dtype=dtype, compressors=_COMPRESSORS)
        group.create_array("meta/episode_ends", shape=(0,), chunks=(1 << 16,), dtype="int64", fill_value=_UNSET,
                           compressors=_COMPRESSORS)
        keys = {k: {"shape": [int(s) for s in shape], "dtype": np.dtype(dt).str} for k, (shape, dt) in schema.items()}
        group.attrs.update({"format": FORMAT, "keys": keys, **(attrs or {})})
        buf = cls(group, path)
        buf.validate()
        return buf

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r", verify: bool = False) -> ReplayBuffer:
        """Open and validate an existing store (``mode="a"`` to append); ``verify=True`` also reads
        every chunk of the complete episodes (checksums included)."""
        path = Path(path)
        if not path.exists():
            raise ValueError(f"no replay buffer at {path}")
        try:
            group = zarr.open_group(str(path), mode=mode)
        except Exception as err:  # zarr raises several types for a non-group path
            raise ValueError(f"{path} is not a zarr group: {err}") from None
        if group.attrs.get("format") != FORMAT:
            raise ValueError(f"{path} is not a sheafpolicy replay buffer (attrs['format'] != {FORMAT!r})")
        buf = cls(group, path)
        buf.validate()
        if verify:
            buf.verify()
        return buf

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistency of the store."""
        where = self.path or "replay buffer"
        if "meta/episode_ends" not in self.group:
            raise ValueError(f"{where}: meta/episode_ends is missing")
        ends_arr = self.group["meta/episode_ends"]
        if ends_arr.ndim != 1 or ends_arr.dtype != np.int64:
            raise ValueError(f"{where}: meta/episode_ends must be int64 [E], got {ends_arr.dtype} {ends_arr.shape}")
        ends = self._committed_ends(self._read("meta/episode_ends", slice(None)))
        if len(ends) and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            raise ValueError(f"{where}: meta/episode_ends is not strictly increasing and positive: {ends[:10]}...")
        n = int(ends[-1]) if len(ends) else 0
        data = self.group["data"] if "data" in self.group else None
        if data is None:
            raise ValueError(f"{where}: the data group is missing")
        stored = {k for k, _ in data.arrays()} | {
            f"{g}/{k}" for g, sub in _walk_groups(data) for k, _ in sub.arrays()
        }
        extra = stored - set(self.schema)
        if extra:
            raise ValueError(f"{where}: data has keys not in the schema (hand-edited?): {sorted(extra)}")
        for key, (shape, dtype) in self.schema.items():
            if f"data/{key}" not in self.group:
                raise ValueError(f"{where}: data/{key} is missing")
            arr = self.group[f"data/{key}"]
            if arr.dtype != dtype or tuple(arr.shape[1:]) != shape:
                raise ValueError(f"{where}: data/{key} is {arr.dtype} {arr.shape}, the schema says {dtype} [T, *{shape}]")
            if arr.shape[0] < n:
                raise ValueError(f"{where}: data/{key} is truncated: {arr.shape[0]} steps, episodes need {n}")
            needed = math.ceil(n / arr.chunks[0])
            if needed and arr.nchunks_initialized < needed:
                raise ValueError(f"{where}: data/{key} lacks chunks ({arr.nchunks_initialized} of {needed} present)")
        self._ends = ends

    @staticmethod
    def _committed_ends(raw: np.ndarray) -> np.ndarray:
        """Drop trailing never-written ends (an interrupted append)."""
        k = len(raw)
        while k and raw[k - 1] == _UNSET:
            k -= 1
        return raw[:k].astype(np.int64)

    def _read(self, name: str, rows: slice) -> np.ndarray:
        """``group[name][rows]``; an undecodable chunk (checksum, decompression) is a ``ValueError``."""
        try:
            return self.group[name][rows]
        except Exception as err:  # zarr / numcodecs raise several types for a corrupted chunk
            raise ValueError(f"{self.path or 'replay buffer'}: {name} is corrupted (rows {rows.start or 0}..{'end' if rows.stop is None else rows.stop}): "
                             f"{err}") from None

    def verify(self) -> None:
        """Read every chunk of the complete episodes; ``ValueError`` naming the first corrupted one."""
        for key in self.schema:
            step = self.group[f"data/{key}"].chunks[0]
            for start in range(0, self.n_steps, step):
                self._read(f"data/{key}", slice(start, min(start + step, self.n_steps)))

    def fingerprint(self) -> dict:
        """``{"episodes", "steps", "episode_ends_sha256", "attrs_sha256"}``: what identifies the data a
        reader sees (equal fingerprints: the same episodes with the same attributes)."""
        attrs = json.dumps(self.attrs, sort_keys=True, default=str).encode("utf-8")
        return {
            "episodes": self.n_episodes,
            "steps": self.n_steps,
            "episode_ends_sha256": hashlib.sha256(self._ends.astype("<i8").tobytes()).hexdigest(),
            "attrs_sha256": hashlib.sha256(attrs).hexdigest(),
        }

    # -- reading ----------------------------------------------------------------------------
    @property
    def episode_ends(self) -> np.ndarray:
        return self._ends.copy()

    @property
    def n_episodes(self) -> int:
        return len(self._ends)

    @property
    def n_steps(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def keys(self) -> list[str]:
        return list(self.schema)

    @property
    def attrs(self) -> dict:
        return self.group.attrs.asdict()

    def array(self, key: str) -> np.ndarray:
        """All complete steps of ``key``: ``[n_steps, ...]``."""
        if key not in self.schema:
            raise ValueError(f"unknown key {key!r}; keys are {self.keys}")
        return self._read(f"data/{key}", slice(0, self.n_steps))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        if not 0 <= i < self.n_episodes:
            raise ValueError(f"episode {i} out of range [0, {self.n_episodes})")
        start = int(self._ends[i - 1]) if i else 0
        end = int(self._ends[i])
        return {k: self._read(f"data/{k}", slice(start, end)) for k in self.schema}

    # -- writing ----------------------------------------------------------------------------
    def trim(self) -> int:
        """Drop the steps of an unfinished episode; returns how many were dropped."""
        dropped = 0
        for key in self.schema:
            arr = self.group[f"data/{key}"]
            if arr.shape[0] > self.n_steps:
                dropped = max(dropped, arr.shape[0] - self.n_steps)
                arr.resize((self.n_steps, *arr.shape[1:]))
        ends = self.group["meta/episode_ends"]
        if ends.shape[0] > self.n_episodes:
            ends.resize((self.n_episodes,))
        return dropped

    def truncate(self, n_episodes: int) -> None:
        """Keep only the first ``n_episodes`` complete episodes (drop the later ones and their steps)."""
        if not 0 <= n_episodes <= self.n_episodes:
            raise ValueError(f"truncate: {n_episodes} is not in [0, {self.n_episodes}]")
        self._ends = self._ends[:n_episodes]
        self.group["meta/episode_ends"].resize((n_episodes,))
        self.trim()

    def append_episode(self, episode: dict[str, np.ndarray]) -> None:
        """Append one episode (``key -> [T, ...]``, every schema key, equal ``T >= 1``)."""
        missing, extra = set(self.schema) - set(episode), set(episode) - set(self.schema)
        if missing or extra:
            raise ValueError(f"episode keys differ from the schema: missing {sorted(missing)}, extra {sorted(extra)}")
        lengths = {len(v) for v in episode.values()}
        if len(lengths) != 1 or 0 in lengths:
            raise ValueError(f"episode arrays must share one length >= 1, got {sorted(lengths)}")
        (length,) = lengths
        self.trim()
        for key, (shape, dtype) in self.schema.items():
            value = np.asarray(episode[key])
            if tuple(value.shape[1:]) != shape:
                raise ValueError(f"episode[{key!r}] has step shape {value.shape[1:]}, the schema says {shape}")
            self.group[f"data/{key}"].append(value.astype(dtype, copy=False))
        new_end = self.n_steps + length
        self.group["meta/episode_ends"].append(np.array([new_end], np.int64))
        self._ends = np.append(self._ends, new_end)

    def update_attrs(self, **attrs) -> None:
        self.group.attrs.update(attrs)


def _walk_groups(group: zarr.Group, prefix: str = ""):
    """``(path, subgroup)`` for every nested group below ``group``."""
    for name, sub in group.groups():
        path = f"{prefix}{name}"
        yield path, sub
        yield from _walk_groups(sub, path + "/")
