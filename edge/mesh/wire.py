"""The mesh wire format, version 1: one header and a batch of fixed-size tree records.

All fields little endian, no padding (docs/mesh.md has the same table)::

    header (30 B)  magic "EM" | version u8 (=1) | kind u8 | epoch_ns i64 | base_ns i64
                   | seq u32 | count u16 | origin_crc u32
    record (39 B)  tree_id u32 | version u32 | east_mm i32 | north_mm i32
                   | sigma_e u16 (0.1 mm) | sigma_n u16 (0.1 mm) | rho i16 (1/32767)
                   | sys_pos u8 (1/255) | dbh u16 (0.01 cm) | sigma_dbh u16 (0.001 cm)
                   | sys_dbh u8 (1/255) | n_obs u16 | first_ms i32 | last_ms i32 | flags u8

- kind: 0 delta (changed trees), 1 full refresh (every own tree), 2 state (a query reply).
- epoch_ns: when the sender's node started (UTC ns); a newer epoch replaces the unit's state (a
  restarted unit), an older one is stale. version: per tree, grows with every change within an
  epoch; a record whose version is not newer than the stored one is ignored (idempotent).
- Positions: site ENU, mm. sigma_e/n and rho give the 2x2 covariance (random + systematic);
  sys_pos: the share of it that is systematic (GNSS bias, calibration); sigma_dbh and sys_dbh
  likewise for DBH (its systematic part: the stem's shape against the girth DBH).
- first_ms/last_ms: first and last observation, ms relative to base_ns.
- flags: bit 0 lidar, 1 camera, 2 circle, 3 extreme, 4 slices, 5 other provenance,
  7 removed (a tombstone: the tree was merged away; only tree_id and version count).
- origin_crc: CRC-32 of the site origin (lat, lon at 1e-9 deg, h at 1 mm): units with different
  origins are in different frames and are not mixed.

:func:`decode` validates everything and raises :class:`WireError` (with a reason key for the
counters) for a malformed message; records with out-of-range values are dropped one by one and
counted, the rest of the batch is kept.
"""

from __future__ import annotations

import struct
import zlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from edge.errors import EdgeError
from edge.fusion.estimate import TreeEstimate

MAGIC = b"EM"
WIRE_VERSION = 1
KIND_DELTA, KIND_FULL, KIND_STATE = 0, 1, 2
KINDS = (KIND_DELTA, KIND_FULL, KIND_STATE)
HEADER = struct.Struct("<2sBBqqIHI")
RECORD = np.dtype(
    [
        ("tree_id", "<u4"),
        ("version", "<u4"),
        ("east_mm", "<i4"),
        ("north_mm", "<i4"),
        ("sigma_e", "<u2"),
        ("sigma_n", "<u2"),
        ("rho", "<i2"),
        ("sys_pos", "u1"),
        ("dbh", "<u2"),
        ("sigma_dbh", "<u2"),
        ("sys_dbh", "u1"),
        ("n_obs", "<u2"),
        ("first_ms", "<i4"),
        ("last_ms", "<i4"),
        ("flags", "u1"),
    ]
)
assert HEADER.size == 30 and RECORD.itemsize == 39

FLAG_REMOVED = 0x80
TOKENS = ("lidar", "camera", "circle", "extreme", "slices")
FLAG_OTHER = 1 << len(TOKENS)
_SIGMA_POS_M = 1e-4  # per unit of sigma_e / sigma_n
_DBH_CM = 0.01
_SIGMA_DBH_CM = 0.001
_MS = 1_000_000


class WireError(EdgeError):
    """A message that cannot be decoded; ``reason`` is the counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Limits:
    """What a decoder accepts (see MeshConfig)."""

    max_batch: int = 1000
    max_abs_coordinate_m: float = 50_000.0
    min_sigma_pos_m: float = 0.001
    min_sigma_dbh_cm: float = 0.01
    max_dbh_cm: float = 400.0


@dataclass(frozen=True)
class Batch:
    """A decoded message: header fields and the accepted records (a RECORD array)."""

    kind: int
    epoch_ns: int
    base_ns: int
    seq: int
    origin_crc: int
    records: np.ndarray
    rejected: Counter[str]


def origin_crc(origin: tuple[float, float, float]) -> int:
    """CRC-32 of a site origin (lat, lon deg at 1e-9 deg; h m at 1 mm)."""
    lat, lon, h = origin
    text = f"{round(lat * 1e9)}:{round(lon * 1e9)}:{round(h * 1e3)}"
    return zlib.crc32(text.encode("ascii"))


def flags_of(based_on: str) -> int:
    """Provenance bits of a ``based_on`` string ("circle+lidar+slices")."""
    flags = 0
    for token in (t for t in based_on.split("+") if t):
        flags |= (1 << TOKENS.index(token)) if token in TOKENS else FLAG_OTHER
    return flags


def based_on_of(flags: int) -> str:
    """The ``based_on`` string of provenance bits (sorted tokens, "other" for the rest)."""
    tokens = [t for i, t in enumerate(TOKENS) if flags & (1 << i)]
    if flags & FLAG_OTHER:
        tokens.append("other")
    return "+".join(sorted(tokens))


def _u16(x: np.ndarray, scale: float) -> np.ndarray:
    return np.clip(np.round(x / scale), 0, 65535).astype(np.uint16)


def _share(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(x * 255), 0, 254).astype(np.uint8)


def encode_trees(
    trees: Sequence[TreeEstimate],
    versions: Sequence[int],
    base_ns: int,
    sys_pos: Sequence[float] | None = None,
    sys_dbh: Sequence[float] | None = None,
) -> np.ndarray:
    """RECORD array of own trees (quantized). ``sys_pos``/``sys_dbh``: the systematic share of
    each tree's position / DBH variance in [0, 1] (default 0.5). ValueError when a tree holds a
    non-finite value (callers count and skip it)."""
    n = len(trees)
    out = np.zeros(n, dtype=RECORD)
    if n == 0:
        return out
    east = np.array([t.east_m for t in trees], dtype=np.float64)
    north = np.array([t.north_m for t in trees], dtype=np.float64)
    cov = np.array([np.asarray(t.cov_en, dtype=np.float64) for t in trees]).reshape(n, 2, 2)
    dbh = np.array([t.dbh_cm for t in trees], dtype=np.float64)
    sdbh = np.array([t.sigma_dbh_cm for t in trees], dtype=np.float64)
    finite = np.isfinite(np.column_stack([east, north, dbh, sdbh, cov.reshape(n, 4)])).all(1)
    if not finite.all():
        bad = [trees[i].tree_id for i in np.flatnonzero(~finite)]
        raise ValueError(f"trees {bad}: non-finite values")
    se = np.sqrt(np.maximum(cov[:, 0, 0], 0.0))
    sn = np.sqrt(np.maximum(cov[:, 1, 1], 0.0))
    denom = se * sn
    rho = np.divide(cov[:, 0, 1], denom, out=np.zeros(n), where=denom > 0)
    out["tree_id"] = [t.tree_id for t in trees]
    out["version"] = np.asarray(versions, dtype=np.uint32)
    out["east_mm"] = np.round(east * 1000.0).astype(np.int32)
    out["north_mm"] = np.round(north * 1000.0).astype(np.int32)
    out["sigma_e"] = _u16(se, _SIGMA_POS_M)
    out["sigma_n"] = _u16(sn, _SIGMA_POS_M)
    out["rho"] = np.clip(np.round(rho * 32767), -32700, 32700).astype(np.int16)
    out["sys_pos"] = _share(np.full(n, 0.5) if sys_pos is None else np.asarray(sys_pos, float))
    out["dbh"] = _u16(dbh, _DBH_CM)
    out["sigma_dbh"] = _u16(sdbh, _SIGMA_DBH_CM)
    out["sys_dbh"] = _share(np.full(n, 0.5) if sys_dbh is None else np.asarray(sys_dbh, float))
    out["n_obs"] = np.clip([t.n_obs for t in trees], 0, 65535).astype(np.uint16)
    out["first_ms"] = _ms(np.array([t.first_seen_ns for t in trees], dtype=np.int64), base_ns)
    out["last_ms"] = _ms(np.array([t.last_seen_ns for t in trees], dtype=np.int64), base_ns)
    out["flags"] = [flags_of(t.based_on) for t in trees]
    return out


def encodable(tree: TreeEstimate) -> bool:
    """Whether ``tree`` can be encoded (``encode_trees`` refuses non-finite values)."""
    try:
        encode_trees([tree], [1], tree.first_seen_ns)
    except ValueError:
        return False
    return True


def same_summary(a: np.void, b: np.void) -> bool:
    """Two records (RECORD) that say the same of a tree, their versions aside."""
    x, y = a.copy(), b.copy()
    x["version"] = 0
    y["version"] = 0
    return x.tobytes() == y.tobytes()


def tombstones(tree_ids: Sequence[int], versions: Sequence[int]) -> np.ndarray:
    """RECORD array of removal records."""
    out = np.zeros(len(tree_ids), dtype=RECORD)
    out["tree_id"] = np.asarray(tree_ids, dtype=np.uint32)
    out["version"] = np.asarray(versions, dtype=np.uint32)
    out["flags"] = FLAG_REMOVED
    return out


def _ms(t_ns: np.ndarray, base_ns: int) -> np.ndarray:
    return np.clip((t_ns - base_ns) // _MS, -(2**31), 2**31 - 1).astype(np.int32)


def encode(
    kind: int, epoch_ns: int, base_ns: int, seq: int, crc: int, records: np.ndarray
) -> bytes:
    """One message: header + records (at most 65535)."""
    if records.dtype != RECORD or len(records) > 65535:
        raise ValueError("records must be a RECORD array of at most 65535 entries")
    head = HEADER.pack(MAGIC, WIRE_VERSION, kind, epoch_ns, base_ns, seq & 0xFFFFFFFF,
                       len(records), crc)
    return head + records.tobytes()


def decode(payload: bytes, limits: Limits | None = None) -> Batch:
    """Validate and decode one message. WireError for a malformed one (bad magic, unknown
    version or kind, truncated or oversized batch); out-of-range records are dropped and counted
    in ``Batch.rejected`` by reason."""
    limits = limits or Limits()
    if len(payload) < HEADER.size:
        raise WireError("truncated", f"{len(payload)} bytes, a header is {HEADER.size}")
    magic, version, kind, epoch, base, seq, count, crc = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise WireError("bad_magic", f"magic {magic!r}")
    if version != WIRE_VERSION:
        raise WireError("unknown_version", f"wire version {version}, this decoder reads 1")
    if kind not in KINDS:
        raise WireError("unknown_kind", f"kind {kind}")
    if count > limits.max_batch:
        raise WireError("oversized", f"{count} records, at most {limits.max_batch}")
    expected = HEADER.size + count * RECORD.itemsize
    if len(payload) != expected:
        reason = "truncated" if len(payload) < expected else "trailing_bytes"
        raise WireError(reason, f"{len(payload)} bytes for {count} records, expected {expected}")
    if epoch <= 0:
        raise WireError("bad_epoch", f"epoch {epoch}")
    rec = np.frombuffer(payload, dtype=RECORD, count=count, offset=HEADER.size)
    ok, rejected = validate(rec, limits)
    return Batch(kind, epoch, base, seq, crc, rec[ok].copy(), rejected)


def validate(rec: np.ndarray, limits: Limits) -> tuple[np.ndarray, Counter[str]]:
    """Mask of acceptable records and the counts of the rejected ones by reason (the first
    failing check of a record names it)."""
    live = (rec["flags"] & FLAG_REMOVED) == 0
    checks = (
        ("bad_flags", live & ((rec["flags"] & 0x40) != 0)),
        ("absurd_coordinate", live & (
            (np.abs(rec["east_mm"].astype(np.int64)) > limits.max_abs_coordinate_m * 1000)
            | (np.abs(rec["north_mm"].astype(np.int64)) > limits.max_abs_coordinate_m * 1000))),
        ("sigma_too_small", live & (
            (np.minimum(rec["sigma_e"], rec["sigma_n"]) * _SIGMA_POS_M < limits.min_sigma_pos_m)
            | (rec["sigma_dbh"] * _SIGMA_DBH_CM < limits.min_sigma_dbh_cm))),
        ("bad_correlation", live & (np.abs(rec["rho"].astype(np.int32)) > 32700)),
        ("absurd_dbh", live & ((rec["dbh"] == 0) | (rec["dbh"] * _DBH_CM > limits.max_dbh_cm))),
        ("bad_share", live & ((rec["sys_pos"] == 255) | (rec["sys_dbh"] == 255))),
        ("no_observations", live & (rec["n_obs"] == 0)),
        ("bad_times", live & (rec["last_ms"] < rec["first_ms"])),
        ("bad_version", rec["version"] == 0),
    )
    bad = np.zeros(len(rec), dtype=bool)
    rejected: Counter[str] = Counter()
    for reason, mask in checks:
        new = mask & ~bad
        if new.any():
            rejected[reason] += int(new.sum())
        bad |= mask
    # one tree id twice in one batch is ambiguous: keep none of them
    ids, counts = np.unique(rec["tree_id"], return_counts=True)
    dup = np.isin(rec["tree_id"], ids[counts > 1]) & ~bad
    if dup.any():
        rejected["duplicate_tree"] += int(dup.sum())
        bad |= dup
    return ~bad, rejected


@dataclass(frozen=True)
class Decoded:
    """Float values of RECORD entries (site ENU m, m^2, cm, cm^2, ns): the one conversion every
    unit applies, so all fuse identical numbers."""

    east_m: np.ndarray
    north_m: np.ndarray
    cov_en: np.ndarray  # (n, 2, 2)
    sys_pos: np.ndarray
    dbh_cm: np.ndarray
    var_dbh: np.ndarray
    sys_dbh: np.ndarray
    n_obs: np.ndarray
    first_ns: np.ndarray
    last_ns: np.ndarray
    flags: np.ndarray


def to_values(rec: np.ndarray, base_ns: np.ndarray | int) -> Decoded:
    """Quantized records -> floats (``base_ns`` per record or one for all)."""
    se = rec["sigma_e"].astype(np.float64) * _SIGMA_POS_M
    sn = rec["sigma_n"].astype(np.float64) * _SIGMA_POS_M
    rho = rec["rho"].astype(np.float64) / 32767.0
    cov = np.empty((len(rec), 2, 2))
    cov[:, 0, 0] = se * se
    cov[:, 1, 1] = sn * sn
    cov[:, 0, 1] = cov[:, 1, 0] = rho * se * sn
    base = np.asarray(base_ns, dtype=np.int64)
    return Decoded(
        east_m=rec["east_mm"].astype(np.float64) / 1000.0,
        north_m=rec["north_mm"].astype(np.float64) / 1000.0,
        cov_en=cov,
        sys_pos=rec["sys_pos"].astype(np.float64) / 255.0,
        dbh_cm=rec["dbh"].astype(np.float64) * _DBH_CM,
        var_dbh=(rec["sigma_dbh"].astype(np.float64) * _SIGMA_DBH_CM) ** 2,
        sys_dbh=rec["sys_dbh"].astype(np.float64) / 255.0,
        n_obs=rec["n_obs"].astype(np.int64),
        first_ns=base + rec["first_ms"].astype(np.int64) * _MS,
        last_ns=base + rec["last_ms"].astype(np.int64) * _MS,
        flags=rec["flags"].astype(np.int64),
    )
