"""Recorded gate features: one row per served frame, sharded Parquet files that survive a killed server.

A row holds the gate's input (the hidden state at the last prompt token, (d,) float32) and what the request said
about the frame (route, seed, frame index, ego pose and motion as the client sent them) plus what the server did
(mode asked for, gate probability, decision, branch taken). Labels are built later from these rows and the
closed-loop outcomes (`bluevla.models.toolkit.labels`); calibration reads `gate_prob`
(`bluevla.models.toolkit.gate_calibrate`).

Durability: rows are buffered in memory and written `shard_rows` at a time, or as soon as the oldest buffered
row is `max_age_s` old (checked on each write). Each shard is written under a
dot-prefixed temporary name, fsynced, atomically renamed to `features-<session>-<index>.parquet`, and the directory
entry fsynced. A killed process therefore loses at most the rows of the shard being filled; a finished shard is
either complete or absent, and `read_features` ignores temporary files.
"""

from __future__ import annotations

import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# Metadata columns: name → (arrow type, value used when a row does not give it).
# Missing numbers read back as NaN (floats) or -1 (ints), missing strings as "".
META_COLUMNS: dict[str, tuple[pa.DataType, Any]] = {
    "route_id": (pa.string(), ""),
    "seed": (pa.int64(), -1),
    "frame": (pa.int64(), -1),  # frame index within the route, as the client counts
    "x": (pa.float64(), float("nan")),  # ego world position, metres
    "y": (pa.float64(), float("nan")),
    "yaw": (pa.float64(), float("nan")),  # radians
    "speed": (pa.float64(), float("nan")),  # m/s
    "acceleration": (pa.float64(), float("nan")),  # m/s², signed, along the heading
    "acceleration_l2": (pa.float64(), float("nan")),  # m/s², L2 norm of the 3-D acceleration (|acceleration| without)
    "steer": (pa.float64(), float("nan")),  # last applied steering command, [-1, 1]
    "mode": (pa.string(), ""),  # mode asked for: gate | language | direct
    "gate_prob": (pa.float64(), float("nan")),  # the gate's p for this frame
    "language": (pa.bool_(), False),  # the gate's decision (p >= threshold)
    "branch": (pa.string(), ""),  # branch actually run: language | direct
    "request_id": (pa.string(), ""),
    "time": (pa.float64(), float("nan")),  # unix seconds when the row was recorded
}
SHARD_PREFIX = "features-"
SHARD_SUFFIX = ".parquet"


@dataclass(frozen=True)
class FeatureTable:
    """All recorded rows of a directory, in shard order then row order."""

    hidden: np.ndarray  # (N, d) float32 gate inputs
    columns: dict[str, np.ndarray]  # META_COLUMNS name → (N,) array (str, int64, float64 or bool)

    def __len__(self) -> int:
        return int(self.hidden.shape[0])


def _shard_paths(directory: Path) -> list[Path]:
    """Finished shards only: temporaries start with a dot and end in .tmp."""
    return sorted(
        p for p in directory.iterdir() if p.name.startswith(SHARD_PREFIX) and p.name.endswith(SHARD_SUFFIX)
    )


class FeatureRecorder:
    """Thread-safe appender of (hidden, meta) rows to sharded Parquet files in `directory`."""

    def __init__(self, directory: str | os.PathLike, shard_rows: int = 256, max_age_s: float | None = 30.0):
        if shard_rows < 1:
            raise ValueError(f"shard_rows: must be >= 1, got {shard_rows}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.shard_rows = shard_rows
        # A shard is also written once its first row is this old, so a running server's rows reach disk
        # (and `bluevla gate calibrate`) within seconds under light traffic; None: by count only.
        self.max_age_s = max_age_s
        self._first_row_at: float | None = None
        # A session token keeps shards of several recorders (or restarts) in one directory apart.
        self.session = f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}-{secrets.token_hex(3)}"
        self._lock = threading.Lock()
        self._hidden: list[np.ndarray] = []
        self._meta: list[dict[str, Any]] = []
        self._dim: int | None = None
        self._shards_written = 0
        self._closed = False
        self.rows_written = 0  # rows in finished shards

    def write(self, hidden: np.ndarray, meta: dict[str, Any]) -> None:
        """Buffer one frame's row; writes a shard when `shard_rows` rows are buffered."""
        vector = np.asarray(hidden, dtype=np.float32).reshape(-1)  # (d,)
        unknown = sorted(set(meta) - set(META_COLUMNS))
        if unknown:
            raise ValueError(f"meta: unknown keys {unknown}; known: {sorted(META_COLUMNS)}")
        row = dict(meta)
        row.setdefault("time", time.time())
        with self._lock:
            if self._closed:
                raise ValueError(f"recorder for {self.directory} is closed")
            if self._dim is None:
                self._dim = int(vector.shape[0])
            elif vector.shape[0] != self._dim:
                raise ValueError(f"hidden: expected ({self._dim},) like earlier rows, got ({vector.shape[0]},)")
            self._hidden.append(vector.copy())
            self._meta.append(row)
            now = time.monotonic()
            if self._first_row_at is None:
                self._first_row_at = now
            old = self.max_age_s is not None and now - self._first_row_at >= self.max_age_s
            if len(self._hidden) >= self.shard_rows or old:
                self._write_shard_locked()

    def flush(self) -> None:
        """Write the buffered rows as a (possibly short) shard now."""
        with self._lock:
            self._write_shard_locked()

    def close(self) -> None:
        """Flush and refuse further writes; safe to call twice."""
        with self._lock:
            if not self._closed:
                self._write_shard_locked()
                self._closed = True

    def __enter__(self) -> FeatureRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write_shard_locked(self) -> None:
        if not self._hidden:
            return
        table = _rows_to_table(np.stack(self._hidden), self._meta)
        name = f"{SHARD_PREFIX}{self.session}-{self._shards_written:06d}{SHARD_SUFFIX}"
        final = self.directory / name
        temp = self.directory / f".{name}.tmp"
        with open(temp, "wb") as handle:
            pq.write_table(table, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, final)
        _fsync_directory(self.directory)
        self._shards_written += 1
        self.rows_written += len(self._hidden)
        self._hidden, self._meta = [], []
        self._first_row_at = None


def _fsync_directory(directory: Path) -> None:
    """Make the rename itself durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _rows_to_table(hidden: np.ndarray, meta: list[dict[str, Any]]) -> pa.Table:
    n, d = hidden.shape
    flat = pa.array(hidden.reshape(-1), type=pa.float32())
    arrays = {"hidden": pa.FixedSizeListArray.from_arrays(flat, d)}
    for name, (kind, _missing) in META_COLUMNS.items():
        values = [_plain(row.get(name)) for row in meta]
        try:
            arrays[name] = pa.array(values, type=kind)
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError) as exc:
            raise ValueError(f"meta[{name!r}]: {exc}") from exc
    return pa.table(arrays)


def _plain(value: Any) -> Any:
    """numpy scalars → Python scalars so Arrow converts them by value."""
    return value.item() if isinstance(value, np.generic) else value


def read_features(directory: str | os.PathLike) -> FeatureTable:
    """All finished shards of `directory` (temporary, half-written files are ignored)."""
    root = Path(directory)
    if not root.is_dir():
        raise FileNotFoundError(f"features directory not found: {root}")
    tables = []
    for path in _shard_paths(root):
        try:
            tables.append(pq.read_table(path))
        except (pa.ArrowInvalid, OSError) as exc:
            raise ValueError(f"feature shard {path}: unreadable ({exc})") from exc
    if not tables:
        empty = {name: np.asarray([], dtype=_numpy_dtype(kind)) for name, (kind, _) in META_COLUMNS.items()}
        return FeatureTable(hidden=np.zeros((0, 0), dtype=np.float32), columns=empty)
    dims = {t.schema.field("hidden").type.list_size for t in tables}
    if len(dims) != 1:
        raise ValueError(f"features directory {root}: shards disagree on the hidden size {sorted(dims)}")
    (d,) = dims
    hidden_parts, columns = [], {name: [] for name in META_COLUMNS}
    for table in tables:
        hidden_parts.append(table.column("hidden").combine_chunks().flatten().to_numpy().reshape(-1, d))
        for name, (kind, missing) in META_COLUMNS.items():
            if name in table.column_names:
                values = table.column(name).fill_null(missing).to_numpy(zero_copy_only=False)
            else:  # shards from an older recorder without this column
                values = np.full(table.num_rows, missing)
            columns[name].append(np.asarray(values).astype(_numpy_dtype(kind)))
    hidden = np.ascontiguousarray(np.concatenate(hidden_parts), dtype=np.float32)
    return FeatureTable(hidden=hidden, columns={k: np.concatenate(v) for k, v in columns.items()})


def load_hidden_states(path: str | os.PathLike) -> np.ndarray:
    """(N, d) float32 hidden states from a features directory, an .npy array or an .npz with `hidden`."""
    path = Path(path)
    if path.is_dir():
        return read_features(path).hidden
    if not path.is_file():
        raise FileNotFoundError(f"hidden states not found: {path}")
    if path.suffix == ".npy":
        hidden = np.load(path, allow_pickle=False)
    elif path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            if "hidden" not in data:
                raise ValueError(f"{path}: no 'hidden' array (has {sorted(data.files)})")
            hidden = data["hidden"]
    else:
        raise ValueError(f"{path}: expected a features directory, .npy or .npz")
    if hidden.ndim != 2:
        raise ValueError(f"{path}: hidden states must be (N, d), got shape {hidden.shape}")
    return np.ascontiguousarray(hidden, dtype=np.float32)


def _numpy_dtype(kind: pa.DataType) -> Any:
    if pa.types.is_string(kind):
        return str
    if pa.types.is_boolean(kind):
        return bool
    if pa.types.is_integer(kind):
        return np.int64
    return np.float64


__all__ = ["FeatureRecorder", "FeatureTable", "META_COLUMNS", "load_hidden_states", "read_features"]
