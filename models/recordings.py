"""Loading, saving and standardising real recordings (marker trajectories plus optional labels).

`Recordings` holds N sequences padded to a common length:

    y [N, T, D] float (NaN at padding and at masked frames whose values are missing),
    mask [N, T] bool (True = observed frame), lengths [N] int (frames per sequence),
    lane / front / action / label [N, T] int or None (-1 at padding),
    columns (the D value-column names), sequence_ids [N] (ids as found in the file).

CSV format (long, one row per frame, comma separated, one header line):

    sequence,frame,<value column 1>,...,<value column D>[,lane][,front][,action][,label]

`sequence` is an integer id (rows of one sequence are contiguous; sequences keep their order in
the file), `frame` runs 0, 1, 2, ... within each sequence without gaps, the value columns are
floats (an empty cell or `nan` is a missing value), and the optional trailing columns, recognised
by name, are non-negative integers: lane index, front vehicle (0/1), robot action index, behaviour
label. NPZ format: arrays `y` [N, T, D] float, `lengths` [N] int (or `mask` [N, T] alone, lengths
taken as one past the last observed frame), optional `mask` [N, T] bool (a False inside a
sequence is an explicitly missing frame and is kept), `lane`, `front`, `action`, `label` [N, T]
int, `columns` [D] str and `sequence_ids` [N].

Missing values are never handled silently: `nan_policy="error"` (default) raises naming the file,
sequence, frame and column; `"interpolate"` fills interior gaps of at most `max_gap` frames
linearly per column (longer gaps, and gaps touching either end of a sequence, raise);
`"mask"` sets mask False on every frame with a missing value and keeps the NaN.

Block averaging (`block_average`, `expand_blocks`): the published BP-AR-HMM motion-capture
experiments (Fox et al., NIPS 2009 and Ann. Appl. Stat. 2014; Hughes et al., NIPS 2012) fit
120 Hz markers averaged over windows of 12 frames (10 Hz). `block_average` averages the
observed frames of each block of `block` consecutive frames; `expand_blocks` maps labels of the
blocks back to frames.
"""

from __future__ import annotations

import csv
import itertools
from pathlib import Path
from typing import NamedTuple

import numpy as np

LABEL_COLUMNS = ("lane", "front", "action", "label")
NAN_POLICIES = ("error", "interpolate", "mask")


class Recordings(NamedTuple):
    """Padded sequences and optional per-frame labels (see the module docstring for shapes)."""

    y: np.ndarray
    mask: np.ndarray
    lengths: np.ndarray
    columns: tuple
    lane: np.ndarray | None = None
    front: np.ndarray | None = None
    action: np.ndarray | None = None
    label: np.ndarray | None = None
    sequence_ids: np.ndarray | None = None

    @property
    def labels(self) -> dict:
        """The label columns present, by name."""
        return {name: getattr(self, name) for name in LABEL_COLUMNS
                if getattr(self, name) is not None}


def make_recordings(y, mask=None, *, lengths=None, columns=None, lane=None, front=None,
                    action=None, label=None, sequence_ids=None) -> Recordings:
    """Build `Recordings` from arrays (e.g. a testbed `Demonstrations`): y [N, T, D] float.

    mask defaults to all True inside `lengths`; lengths default to one past the last frame with
    mask True (T when mask is None). Label arrays [N, T] int are copied, -1 beyond lengths.
    """
    y = np.asarray(y)
    if y.ndim != 3 or not np.issubdtype(y.dtype, np.floating):
        raise ValueError(f"y must be a float array [N, T, D], got {y.dtype} {y.shape}")
    n, t_max, d = y.shape
    if mask is None:
        mask = np.ones((n, t_max), dtype=bool)
    mask = np.asarray(mask)
    if mask.dtype != bool or mask.shape != (n, t_max):
        raise ValueError(f"mask must be bool [{n}, {t_max}], got {mask.dtype} {mask.shape}")
    if lengths is None:
        lengths = np.where(mask.any(axis=1), t_max - np.argmax(mask[:, ::-1], axis=1), 0)
    lengths = np.asarray(lengths, dtype=np.int64)
    if lengths.shape != (n,) or (lengths < 0).any() or (lengths > t_max).any():
        raise ValueError(f"lengths must be [{n}] in 0..{t_max}, got {lengths}")
    inside = np.arange(t_max)[None, :] < lengths[:, None]
    columns = tuple(f"y{j}" for j in range(d)) if columns is None else tuple(columns)
    if len(columns) != d:
        raise ValueError(f"columns names {len(columns)} columns for D = {d}")
    labels = {}
    for name, lab in zip(LABEL_COLUMNS, (lane, front, action, label)):
        if lab is not None:
            lab = np.asarray(lab)
            if lab.shape != (n, t_max) or not np.issubdtype(lab.dtype, np.integer):
                raise ValueError(f"{name} must be an integer array [{n}, {t_max}], got "
                                 f"{lab.dtype} {lab.shape}")
            labels[name] = np.where(inside, lab, -1).astype(np.int64)
    ids = np.arange(n) if sequence_ids is None else np.asarray(sequence_ids)
    return Recordings(y=np.where(inside[..., None], y, np.nan), mask=mask & inside,
                      lengths=lengths, columns=columns, sequence_ids=ids, **labels)


class RecordingError(ValueError):
    """A recording file that does not validate; the message names file, sequence and frame."""


# --------------------------------------------------------------------------- public API


def load_recordings(path, *, nan_policy: str = "error", max_gap: int = 5,
                    num_dims: int | None = None, num_lanes: int | None = None,
                    num_actions: int | None = None, num_labels: int | None = None,
                    min_length: int = 1, dtype=np.float64) -> Recordings:
    """Load a `.csv` or `.npz` recording (format in the module docstring) and validate it.

    nan_policy: "error" | "interpolate" | "mask" (see the module docstring); max_gap: longest
    gap (frames) "interpolate" fills. num_dims: required number of value columns. num_lanes /
    num_actions / num_labels: declared label ranges (values must lie in 0..n-1; undeclared
    ranges only require non-negative integers; front is always 0/1). min_length: shortest
    allowed sequence (e.g. AR order + 1). dtype: float dtype of y.
    """
    path = Path(path)
    _check_options(nan_policy, max_gap)  # before reading the file
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        rec = _read_csv(path, dtype)
    elif suffix == ".npz":
        rec = _read_npz(path, dtype)
    else:
        raise RecordingError(f"{path}: unknown format {path.suffix!r} (expected .csv or .npz)")
    return check_recordings(rec, nan_policy=nan_policy, max_gap=max_gap, num_dims=num_dims,
                            num_lanes=num_lanes, num_actions=num_actions, num_labels=num_labels,
                            min_length=min_length, name=str(path))


def _check_options(nan_policy: str, max_gap) -> None:
    if nan_policy not in NAN_POLICIES:
        raise ValueError(f"nan_policy must be one of {NAN_POLICIES}, got {nan_policy!r}")
    if int(max_gap) < 0:
        raise ValueError(f"max_gap must be >= 0, got {max_gap}")


def check_recordings(rec: Recordings, *, nan_policy: str = "error", max_gap: int = 5,
                     num_dims: int | None = None, num_lanes: int | None = None,
                     num_actions: int | None = None, num_labels: int | None = None,
                     min_length: int = 1, name: str = "recordings") -> Recordings:
    """Validate in-memory `Recordings` as :func:`load_recordings` validates a file (same
    options; `name` stands for the file in errors) and apply the NaN policy."""
    _check_options(nan_policy, max_gap)
    ranges = {"lane": num_lanes, "front": 2, "action": num_actions, "label": num_labels}
    _validate(name, rec, num_dims=num_dims, ranges=ranges, min_length=min_length)
    return _apply_nan_policy(name, rec, nan_policy, int(max_gap))


def save_recordings(path, rec: Recordings) -> Path:
    """Write `rec` as `.csv` or `.npz` (by suffix) in the format `load_recordings` reads.

    CSV stores frames 0 .. lengths[i] - 1 of each sequence; a masked frame without any NaN is
    written as all `nan` (CSV has no mask column), so every masked frame comes back masked under
    nan_policy="mask". Floats are written with 17
    significant digits (float64 round-trips exactly).
    """
    path = Path(path)
    y = np.asarray(rec.y)
    mask = np.asarray(rec.mask, dtype=bool)
    lengths = np.asarray(rec.lengths, dtype=np.int64)
    if y.ndim != 3 or mask.shape != y.shape[:2] or lengths.shape != y.shape[:1]:
        raise ValueError(f"rec: y must be [N, T, D] with mask [N, T] and lengths [N]; got "
                         f"{y.shape}, {mask.shape}, {lengths.shape}")
    if len(rec.columns) != y.shape[2]:
        raise ValueError(f"rec.columns has {len(rec.columns)} names for {y.shape[2]} dimensions")
    ids = (np.arange(y.shape[0]) if rec.sequence_ids is None
           else np.asarray(rec.sequence_ids))
    labels = rec.labels
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".npz":
        arrays = {"y": y, "mask": mask, "lengths": lengths,
                  "columns": np.asarray(rec.columns, dtype=str), "sequence_ids": ids}
        arrays.update({k: np.asarray(v) for k, v in labels.items()})
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
        return path
    if path.suffix.lower() != ".csv":
        raise ValueError(f"{path}: unknown format {path.suffix!r} (expected .csv or .npz)")
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["sequence", "frame", *rec.columns, *labels])
        for i in range(y.shape[0]):
            for t in range(lengths[i]):
                # CSV marks a masked frame by NaN: keep its values when some are NaN already,
                # else write all as NaN so it comes back masked.
                row = y[i, t] if mask[i, t] or np.isnan(y[i, t]).any() else y[i, t] * np.nan
                values = ["nan" if np.isnan(v) else repr(float(v)) for v in row]
                writer.writerow([ids[i], t, *values,
                                 *(int(np.asarray(v)[i, t]) for v in labels.values())])
    return path


class Standardiser(NamedTuple):
    """Per-dimension affine map z = (y - mean) / std, and its inverse."""

    mean: np.ndarray
    std: np.ndarray

    def transform(self, y):
        """Standardise: (y - mean) / std."""
        return (np.asarray(y) - self.mean) / self.std

    def inverse(self, z):
        """Undo `transform`."""
        return np.asarray(z) * self.std + self.mean


def standardise(y, mask=None):
    """Standardise y [..., D] with mean / std over observed frames (mask [...] True) only.

    Returns (y_std, Standardiser). Masked frames are transformed too (NaN stays NaN) but do not
    enter the statistics. A dimension that is constant (or has fewer than 2 observed finite
    values) raises.
    """
    y = np.asarray(y)
    if not np.issubdtype(y.dtype, np.floating):
        raise TypeError(f"y must be a float array, got dtype {y.dtype}")
    if mask is None:
        mask = np.ones(y.shape[:-1], dtype=bool)
    mask = np.asarray(mask)
    if mask.dtype != bool or mask.shape != y.shape[:-1]:
        raise ValueError(f"mask must be bool with shape {y.shape[:-1]}, got {mask.dtype} "
                         f"{mask.shape}")
    rows = y[mask]
    if np.isnan(rows).any():
        raise ValueError("y has NaN at observed frames (mask True); mask them first")
    if rows.shape[0] < 2:
        raise ValueError(f"need at least 2 observed frames to standardise, got {rows.shape[0]}")
    mean = rows.mean(axis=0)
    std = rows.std(axis=0)
    flat = np.flatnonzero(~(std > 0))
    if flat.size:
        raise ValueError(f"dimension {flat[0]} of y is constant over observed frames; "
                         "cannot standardise it")
    st = Standardiser(mean=mean.astype(y.dtype), std=std.astype(y.dtype))
    return st.transform(y), st


def block_average(y, mask, block: int, *, min_observed: int = 1):
    """Average y [N, T, D] over blocks of `block` consecutive frames, observed frames only.

    Block b of sequence i covers frames b * block .. (b + 1) * block - 1. Its value is the mean
    of the block's observed frames (mask True); values at masked frames, NaN included, never
    enter. A block with fewer than `min_observed` observed frames is masked (value NaN).
    Trailing partial block: when T is not a multiple of `block`, the last T % block frames form
    a shorter block that is KEPT (averaged over its observed frames, like every block), so
    there are ceil(T / block) blocks and every frame belongs to one (`expand_blocks` inverts
    the layout exactly). Sequences of different lengths (padding masked) end in a partial or
    masked block of their own in the same way.

    Args: y float [N, T, D]; mask bool [N, T] (None: all observed); block int >= 1;
    min_observed int in 1..block. Returns (y_blocks [N, ceil(T / block), D] in y's dtype,
    mask_blocks bool [N, ceil(T / block)]). block = 1 returns y (NaN at masked frames) and the
    mask unchanged.
    """
    from models.validation import check_int

    y = np.asarray(y)
    if not np.issubdtype(y.dtype, np.floating):
        raise TypeError(f"y must be a float array [N, T, D], got dtype {y.dtype}")
    if y.ndim != 3:
        raise ValueError(f"y must have shape [N, T, D], got {y.shape}")
    n, t_max, d = y.shape
    if mask is None:
        mask = np.ones((n, t_max), dtype=bool)
    mask = np.asarray(mask)
    if mask.dtype != bool:
        raise TypeError(f"mask must be a bool array, got dtype {mask.dtype}")
    if mask.shape != (n, t_max):
        raise ValueError(f"mask must have shape [N, T] = ({n}, {t_max}), got {mask.shape}")
    block = check_int("block", block, 1)
    min_observed = check_int("min_observed", min_observed, 1, block)
    bad = mask[..., None] & ~np.isfinite(y)
    if bad.any():
        i, t, j = np.argwhere(bad)[0]
        raise ValueError(f"y is not finite at an observed frame: sequence {i}, frame {t}, "
                         f"dimension {j} (y = {y[i, t, j]}); mask it first")
    num_blocks = -(-t_max // block)
    pad = num_blocks * block - t_max
    w = np.pad(mask, ((0, 0), (0, pad))).reshape(n, num_blocks, block)
    values = np.pad(np.where(mask[..., None], y, 0.0), ((0, 0), (0, pad), (0, 0)))
    sums = values.reshape(n, num_blocks, block, d).sum(axis=2)
    counts = w.sum(axis=2)
    mask_blocks = counts >= min_observed
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / counts[..., None]
    y_blocks = np.where(mask_blocks[..., None], means, np.nan).astype(y.dtype)
    return y_blocks, mask_blocks


def expand_blocks(labels_blocks, block: int, num_frames: int):
    """Labels of blocks [..., B] -> labels of frames [..., num_frames] (`block_average`'s layout).

    Frame t gets the label of block t // block; B must be ceil(num_frames / block), the blocks
    `block_average` makes of num_frames frames (the trailing partial block included).
    """
    from models.validation import check_int

    labels_blocks = np.asarray(labels_blocks)
    block = check_int("block", block, 1)
    num_frames = check_int("num_frames", num_frames, 1)
    if labels_blocks.ndim < 1:
        raise ValueError("labels_blocks must have at least one axis (blocks last)")
    want = -(-num_frames // block)
    if labels_blocks.shape[-1] != want:
        raise ValueError(f"labels_blocks has {labels_blocks.shape[-1]} blocks on its last axis; "
                         f"{num_frames} frames in blocks of {block} make ceil({num_frames} / "
                         f"{block}) = {want}")
    return np.repeat(labels_blocks, block, axis=-1)[..., :num_frames]


# --------------------------------------------------------------------------- readers


def _read_csv(path: Path, dtype) -> Recordings:
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise RecordingError(f"{path}: empty file (expected a header line)") from None
        rows = list(reader)
    if header[:2] != ["sequence", "frame"]:
        raise RecordingError(f"{path}: header must start with 'sequence,frame', got "
                             f"{','.join(header[:2])!r}")
    label_start = len(header)
    while label_start > 2 and header[label_start - 1] in LABEL_COLUMNS:
        label_start -= 1
    columns = tuple(header[2:label_start])
    label_names = header[label_start:]
    if not columns:
        raise RecordingError(f"{path}: no value columns between 'frame' and the label columns")
    if len(set(label_names)) != len(label_names):
        raise RecordingError(f"{path}: duplicate label columns {label_names}")
    for name in columns:
        if name in LABEL_COLUMNS:
            raise RecordingError(f"{path}: label column {name!r} must come after all value "
                                 "columns")
    if not rows:
        raise RecordingError(f"{path}: no data rows")

    seq_ids, frames, values, labels = [], [], [], []
    for line, row in enumerate(rows, start=2):
        if len(row) != len(header):
            raise RecordingError(f"{path}, line {line}: expected {len(header)} columns "
                                 f"({','.join(header)}), got {len(row)}")
        seq = _parse_int(path, line, "sequence", row[0])
        frame = _parse_int(path, line, "frame", row[1], seq=seq)
        where = f"{path}, line {line} (sequence {seq}, frame {frame})"
        vals = []
        for name, cell in zip(columns, row[2:label_start]):
            cell = cell.strip()
            if cell == "" or cell.lower() == "nan":
                vals.append(np.nan)
                continue
            try:
                v = float(cell)
            except ValueError:
                raise RecordingError(f"{where}, column {name!r}: non-numeric value "
                                     f"{cell!r}") from None
            if not np.isfinite(v):
                raise RecordingError(f"{where}, column {name!r}: infinite value {cell!r}")
            vals.append(v)
        labs = [_parse_int(path, line, name, cell, seq=seq, frame=frame)
                for name, cell in zip(label_names, row[label_start:])]
        seq_ids.append(seq)
        frames.append(frame)
        values.append(vals)
        labels.append(labs)

    seq_ids = np.asarray(seq_ids, dtype=np.int64)
    frames = np.asarray(frames, dtype=np.int64)
    # Sequences are contiguous blocks of rows; frames run 0, 1, 2, ... inside each.
    starts = np.flatnonzero(np.r_[True, seq_ids[1:] != seq_ids[:-1]])
    ids = seq_ids[starts]
    if len(np.unique(ids)) != len(ids):
        dup = next(i for i in ids if (ids == i).sum() > 1)
        raise RecordingError(f"{path}: rows of sequence {dup} are not contiguous")
    bounds = np.r_[starts, len(seq_ids)]
    for k, (a, b) in enumerate(itertools.pairwise(bounds)):
        expected = np.arange(b - a)
        bad = np.flatnonzero(frames[a:b] != expected)
        if bad.size:
            j = bad[0]
            raise RecordingError(f"{path}, line {a + j + 2}: sequence {ids[k]} frame "
                                 f"{frames[a + j]} where frame {expected[j]} was expected "
                                 "(frames must be consecutive from 0)")
    lengths = np.diff(bounds)
    n, t_max, d = len(ids), int(lengths.max()), len(columns)
    y = np.full((n, t_max, d), np.nan, dtype=dtype)
    lab = {name: np.full((n, t_max), -1, dtype=np.int64) for name in label_names}
    values = np.asarray(values, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64).reshape(len(rows), len(label_names))
    for k, (a, b) in enumerate(itertools.pairwise(bounds)):
        y[k, : b - a] = values[a:b]
        for j, name in enumerate(label_names):
            lab[name][k, : b - a] = labels[a:b, j]
    mask = np.arange(t_max)[None, :] < lengths[:, None]
    return Recordings(y=y, mask=mask, lengths=lengths, columns=columns, sequence_ids=ids, **lab)


def _parse_int(path, line, name, cell, seq=None, frame=None) -> int:
    where = f"{path}, line {line}"
    if seq is not None:
        where += f" (sequence {seq}" + (f", frame {frame})" if frame is not None else ")")
    cell = cell.strip()
    try:
        value = int(cell)
    except ValueError:
        try:
            f = float(cell)
        except ValueError:
            raise RecordingError(f"{where}, column {name!r}: non-numeric value {cell!r}") from None
        if not (np.isfinite(f) and f == int(f)):
            raise RecordingError(f"{where}, column {name!r}: expected an integer, got "
                                 f"{cell!r}") from None
        value = int(f)
    return value


def _read_npz(path: Path, dtype) -> Recordings:
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:  # a corrupt archive: say which file
        raise RecordingError(f"{path}: cannot read as .npz ({err})") from err
    with data:
        arrays = {k: data[k] for k in data.files}
    if "y" not in arrays:
        raise RecordingError(f"{path}: missing array 'y' (found {sorted(arrays)})")
    y = arrays["y"]
    if y.ndim != 3:
        raise RecordingError(f"{path}: 'y' must have shape [N, T, D], got {y.shape}")
    if not np.issubdtype(y.dtype, np.floating):
        raise RecordingError(f"{path}: 'y' must be a float array, got dtype {y.dtype}")
    n, t_max, d = y.shape
    mask = arrays.get("mask")
    if mask is not None:
        if mask.dtype != bool:
            raise RecordingError(f"{path}: 'mask' must be a bool array, got dtype {mask.dtype}")
        if mask.shape != (n, t_max):
            raise RecordingError(f"{path}: 'mask' must have shape {(n, t_max)}, got {mask.shape}")
    if "lengths" in arrays:
        lengths = arrays["lengths"]
        if not np.issubdtype(lengths.dtype, np.integer) or lengths.shape != (n,):
            raise RecordingError(f"{path}: 'lengths' must be an integer array of shape ({n},), "
                                 f"got {lengths.dtype} {lengths.shape}")
        bad = np.flatnonzero((lengths < 0) | (lengths > t_max))
        if bad.size:
            raise RecordingError(f"{path}: sequence {bad[0]}: length {lengths[bad[0]]} outside "
                                 f"0..{t_max}")
    elif mask is not None:
        lengths = np.where(mask.any(axis=1), t_max - np.argmax(mask[:, ::-1], axis=1), 0)
    else:
        raise RecordingError(f"{path}: needs 'lengths' or 'mask'")
    inside = np.arange(t_max)[None, :] < lengths[:, None]
    if mask is None:
        mask = inside
    elif (mask & ~inside).any():
        i, t = np.argwhere(mask & ~inside)[0]
        raise RecordingError(f"{path}: sequence {i}, frame {t}: mask is True beyond the "
                             f"sequence length {lengths[i]}")
    columns = arrays.get("columns")
    columns = tuple(f"y{j}" for j in range(d)) if columns is None else tuple(map(str, columns))
    if len(columns) != d:
        raise RecordingError(f"{path}: 'columns' names {len(columns)} columns for D = {d}")
    labels = {}
    for name in LABEL_COLUMNS:
        if name in arrays:
            lab = arrays[name]
            if not np.issubdtype(lab.dtype, np.integer):
                raise RecordingError(f"{path}: '{name}' must be an integer array, got dtype "
                                     f"{lab.dtype}")
            if lab.shape != (n, t_max):
                raise RecordingError(f"{path}: '{name}' must have shape {(n, t_max)}, got "
                                     f"{lab.shape}")
            labels[name] = np.where(inside, lab, -1).astype(np.int64)
    ids = arrays.get("sequence_ids", np.arange(n))
    if ids.shape != (n,):
        raise RecordingError(f"{path}: 'sequence_ids' must have shape ({n},), got {ids.shape}")
    # The file's own mask is an explicit statement of missing frames and is kept as it is; the
    # NaN policy then applies to NaN at frames the file says are observed.
    y = np.where(inside[..., None], y, np.nan).astype(dtype)
    return Recordings(y=y, mask=mask & inside, lengths=lengths.astype(np.int64), columns=columns,
                      sequence_ids=ids, **labels)


# --------------------------------------------------------------------------- validation


def _validate(path, rec: Recordings, *, num_dims, ranges, min_length):
    ids = rec.sequence_ids
    if num_dims is not None and rec.y.shape[2] != num_dims:
        raise RecordingError(f"{path}: expected {num_dims} value columns, got {rec.y.shape[2]} "
                             f"({', '.join(rec.columns)})")
    short = np.flatnonzero(rec.lengths < min_length)
    if short.size:
        i = short[0]
        raise RecordingError(f"{path}: sequence {ids[i]} has {rec.lengths[i]} frames, fewer than "
                             f"min_length = {min_length}")
    if np.isinf(rec.y).any():
        i, t, j = np.argwhere(np.isinf(rec.y))[0]
        raise RecordingError(f"{path}: sequence {ids[i]}, frame {t}, column {rec.columns[j]!r}: "
                             "infinite value")
    inside = np.arange(rec.y.shape[1])[None, :] < rec.lengths[:, None]
    for name, lab in rec.labels.items():
        hi = ranges.get(name)
        bad = inside & (lab < 0)
        if hi is not None:
            bad |= inside & (lab >= hi)
        if bad.any():
            i, t = np.argwhere(bad)[0]
            allowed = f"0..{hi - 1}" if hi is not None else "a non-negative integer"
            raise RecordingError(f"{path}: sequence {ids[i]}, frame {t}: {name} = {lab[i, t]} "
                                 f"out of range (expected {allowed})")


def _apply_nan_policy(path, rec: Recordings, policy: str, max_gap: int) -> Recordings:
    ids = rec.sequence_ids
    missing = np.isnan(rec.y) & rec.mask[..., None]
    if not missing.any():
        return rec
    if policy == "error":
        i, t, j = np.argwhere(missing)[0]
        raise RecordingError(
            f"{path}: sequence {ids[i]}, frame {t}, column {rec.columns[j]!r}: missing value "
            f"(NaN); choose nan_policy='interpolate' or 'mask' to accept missing values")
    if policy == "mask":
        return rec._replace(mask=rec.mask & ~missing.any(axis=-1))
    y = rec.y.copy()
    for i, j in zip(*np.nonzero(missing.any(axis=1))):
        n = rec.lengths[i]
        col = y[i, :n, j]  # a view: filling it fills y
        gap = missing[i, :n, j]
        edges = np.diff(np.r_[0, gap.astype(np.int8), 0])
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            where = (f"{path}: sequence {ids[i]}, frames {a}..{b - 1}, column "
                     f"{rec.columns[j]!r}")
            if a == 0 or b == n:
                raise RecordingError(f"{where}: a gap at the start or end of the sequence cannot "
                                     "be interpolated; use nan_policy='mask'")
            if b - a > max_gap:
                raise RecordingError(f"{where}: gap of {b - a} frames is longer than max_gap = "
                                     f"{max_gap}; use nan_policy='mask' or a larger max_gap")
            if not (rec.mask[i, a - 1] and rec.mask[i, b]):
                raise RecordingError(f"{where}: the gap borders a masked frame; cannot "
                                     "interpolate across it")
            w = (np.arange(a, b) - (a - 1)) / (b - a + 1)
            col[a:b] = (1 - w) * col[a - 1] + w * col[b]
    return rec._replace(y=y)
