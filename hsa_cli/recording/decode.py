"""Bulk decoding of message bodies into numpy arrays.

Each decoder takes a batch of one channel's bodies (``Bodies``: the bodies joined, each
preceded by a newline, and the newlines' offsets) and tries, in order: the fixed-point
path (format 2: every number located and parsed by numpy, no per-number Python work), one
regex pass (the fixed key order of this writer, any number spelling), and ``json.loads``
per message (anything else). The keys both fast paths check come from the layout table
(``layouts``), the same entries the writer formats its messages from.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from hsa_cli.recording import layouts as L


class Bodies(NamedTuple):
    """n message bodies of one channel: ``joined`` (each preceded by b"\\n"), ``nl`` (n,)
    offsets of those newlines (a body may hold more: pretty-printed JSON)."""

    n: int
    joined: bytes
    nl: np.ndarray

    def datas(self) -> list[bytes]:
        """The bodies one by one (for the slow path)."""
        ends = np.append(self.nl[1:], len(self.joined)).tolist()
        j = self.joined
        return [j[a + 1 : b] for a, b in zip(self.nl.tolist(), ends, strict=True)]


## Bulk decoding

# regexes over this writer's fixed key order, from the layout table: (pattern, slot names)
_POSE_RE, _ = L.regex("foxglove.PoseInFrame", "position.x")
_TRACK_RE, _ = L.regex("hsa.Tracking", "valid")
_SERVO_STATE_RE, _ = L.regex("hsa.ServoState", "theta_deg.0")
_SERVO_TARGETS_RE, _ = L.regex("hsa.ServoTargets", "theta_deg.0")


def _parse_floats(caps: list[tuple[bytes, ...]] | np.ndarray, k: int) -> np.ndarray | None:
    """Regex captures (n tuples of k byte strings, or an (n, k) bytes array) to an (n, k)
    float array, JSON null as NaN (numpy parses them in C), or None when one of them is
    not a number."""
    if len(caps) == 0:
        return np.zeros((0, k))
    cols = np.asarray(caps, dtype="S")  # sized to the longest: nothing is cut
    if cols.shape != (len(caps), k):
        return None
    null = cols == b"null"
    if null.any():
        cols = np.where(null, b"nan", cols)
    try:
        return cols.astype(np.float64)
    except (ValueError, TypeError):
        return None


def _bulk_json(datas: list[bytes]) -> list[Any]:
    try:
        return json.loads(b"[" + b",".join(datas) + b"]")
    except (ValueError, UnicodeDecodeError):
        out = []
        for d in datas:  # find which one is bad, decode the rest
            try:
                out.append(json.loads(d))
            except (ValueError, UnicodeDecodeError):
                out.append(None)
        return out


def _num_or_nan(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


# Format 2 writes measured numbers as fixed-point text with 9 decimals ("%.9f"). Such a
# number is parsed here without per-number Python or strtod work: every '.' is located,
# the 9 digits after it and the integer digits before it are gathered as arrays, and
# value = (int * 10**9 + frac) / 10**9 -- one correctly rounded division, so exactly what
# float() gives whenever the integer numerator is below 2**53 (|x| < 9e6), within 1 ulp
# otherwise. Each number's key is checked in the bytes before it, so a file with another
# layout (format 1's shortest-repr numbers, other tools, a null) fails the checks and
# takes the regex path.

_FIX_DIGITS = 9
_INT_MAX = 12  # integer digits looked at before a '.'
_P10 = 10 ** np.arange(19, dtype=np.int64)
_DIGIT = np.zeros(256, bool)
_DIGIT[48:58] = True


def _nine_digits(a: np.ndarray, pos: np.ndarray) -> np.ndarray | None:
    """The 9-digit decimal numbers at offsets ``pos`` of ``a`` (int64), or None if any of
    those bytes is not a digit. Eight digits are read as one little-endian u64 and
    combined in three multiply-shift steps (SWAR), in pieces to bound the temporaries."""
    out = np.empty(pos.size, np.int64)
    cols = np.arange(9)
    step = 1 << 16
    for i in range(0, pos.size, step):
        p = pos[i : i + step]
        block = a[p[:, None] + cols] - np.uint8(48)  # (m, 9); a non-digit wraps to >= 10
        if np.any(block > 9):
            return None
        x = np.ascontiguousarray(block[:, :8]).view("<u8").ravel()
        x = (x * np.uint64(10) + (x >> np.uint64(8))) & np.uint64(0x00FF00FF00FF00FF)
        x = (x * np.uint64(100) + (x >> np.uint64(16))) & np.uint64(0x0000FFFF0000FFFF)
        x = (x * np.uint64(10000) + (x >> np.uint64(32))) & np.uint64(0xFFFFFFFF)
        out[i : i + step] = x.astype(np.int64) * 10 + block[:, 8]
    return out


def _fixed_numbers(
    a: np.ndarray, n: int, k: int, nl: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The k fixed-point numbers of each of n newline-separated messages in ``a`` (uint8).

    Returns (values (n, k), start (n, k) offset of each number's first byte, dot (n, k)
    offset of its '.'), or None when the text does not have exactly k such numbers per
    message. ``nl``: the messages' newline offsets when known (``Bodies.nl``).
    Works a byte column at a time (1-D gathers), never on (count, width) blocks.
    """
    dots = np.flatnonzero(a == 46)
    if dots.size != n * k or n == 0:
        return None
    if nl is None:
        nl = np.flatnonzero(a == 10)
    elif nl.size != n or int(nl[-1]) >= a.size or not np.all(a[nl] == 10):
        return None
    if nl.size != n or dots[0] < nl[0] or np.any(np.diff(np.searchsorted(dots, nl)) != k):
        return None
    if dots[0] < _INT_MAX + 1 or dots[-1] + _FIX_DIGITS + 1 >= a.size:
        return None
    frac = _nine_digits(a, dots + 1)
    if frac is None:
        return None
    term = a[dots + _FIX_DIGITS + 1]
    if not np.all((term == 44) | (term == 125) | (term == 93)):  # , } ]
        return None
    intpart = np.zeros(dots.size, np.int64)
    width = np.zeros(dots.size, np.int64)
    idx = np.arange(dots.size)  # numbers whose integer part may go on further left
    for j in range(_INT_MAX + 1):
        c = a[dots[idx] - 1 - j]
        more = _DIGIT[c]
        if j == 0 and not more.all():
            return None  # a '.' without a digit before it
        idx, c = idx[more], c[more]
        if idx.size == 0:
            break
        if j == _INT_MAX:
            return None  # more integer digits than we look at
        intpart[idx] += (c.astype(np.int64) - 48) * _P10[j]
        width[idx] += 1
    neg = a[dots - 1 - width] == 45  # '-'
    start = dots - width - neg
    val = (intpart * 10**_FIX_DIGITS + frac).astype(np.float64) / 1e9
    val = np.where(neg, -val, val)
    return val.reshape(n, k), start.reshape(n, k), dots.reshape(n, k)


def _preceded_by(a: np.ndarray, pos: np.ndarray, key: bytes) -> bool:
    """Whether every offset in ``pos`` is preceded by ``key`` in ``a``: its first two,
    middle and last three bytes are compared (a key's quote, its distinguishing letters
    and its ``":``/``[`` end), enough to tell this writer's layout from any other key
    order while keeping the check to a few 1-D gathers."""
    m = len(key)
    if pos.size == 0:
        return True
    if int(pos.min()) < m:
        return False
    return all(
        np.all(a[pos - m + j] == key[j])
        for j in sorted({0, 1, m // 2, m - 3, m - 2, m - 1} & set(range(m)))
    )


def _gaps_ok(a: np.ndarray, start: np.ndarray, dot: np.ndarray, gaps: Sequence[bytes]) -> bool:
    """Whether the bytes from each number's terminator to the next number's start are
    ``gaps[j]`` (j >= 1; ``gaps[0]``, the key before the first number, is checked by
    ``_preceded_by``): the lengths exactly, and the terminator and the key's letter."""
    for j in range(1, len(gaps)):
        g = gaps[j]
        end = dot[:, j - 1] + _FIX_DIGITS + 1  # the terminator: first byte of the gap
        if not np.all(start[:, j] - end == len(g)) or not np.all(a[end] == g[0]):
            return False
        if len(g) >= 3 and not np.all(a[start[:, j] - 3] == g[-3]):
            return False
    return _preceded_by(a, start[:, 0], gaps[0])


def _ints_between(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """Decimal integers (optionally '-') spanning a[lo:hi] (each 1..18 bytes), or None."""
    width = hi - lo
    if width.size == 0:
        return np.zeros(0, np.int64)
    if np.any(width < 1) or np.any(width > 18):
        return None
    neg = a[lo] == 45
    lo = lo + neg
    width = hi - lo
    if np.any(width < 1):
        return None
    w = int(width.max())
    cols = np.arange(w)
    idx = np.minimum(lo[:, None] + cols, a.size - 1)
    c = a[idx]
    inside = cols < width[:, None]
    if not np.all(_DIGIT[c] | ~inside):
        return None
    place = np.where(inside, width[:, None] - 1 - cols, 0)
    v = np.where(inside, (c.astype(np.int64) - 48) * _P10[place], 0).sum(axis=1)
    return np.where(neg, -v, v)


_POSE_SLOTS = (
    "position.x",
    "position.y",
    "position.z",
    "orientation.x",
    "orientation.y",
    "orientation.z",
    "orientation.w",
)
_POSE_GAPS = L.keys("foxglove.PoseInFrame", _POSE_SLOTS)
_POSE_END = L.after("foxglove.PoseInFrame", "orientation.w")[0]


def _fast_poses(joined: bytes, n: int, nl: np.ndarray | None = None) -> np.ndarray | None:
    """(n, 7) position + quaternion from format-2 PoseInFrame bodies, or None."""
    a = np.frombuffer(joined, np.uint8)
    got = _fixed_numbers(a, n, 7, nl)
    if got is None:
        return None
    val, start, dot = got
    end = a[dot[:, 6] + _FIX_DIGITS + 1]
    if not _gaps_ok(a, start, dot, _POSE_GAPS) or not np.all(end == _POSE_END):
        return None
    return val


_TRACK_KEYS = L.keys("hsa.Tracking", ("valid", "mean_error_m", "frame_number", "motive_time_s"))
assert [k for _n, k, _z in L.flat("hsa.Tracking")[1][-4:]] == ["bool", "fixed", "int", "fixed"]


def _fast_tracking(
    joined: bytes, n: int, nl: np.ndarray | None = None
) -> tuple[np.ndarray, ...] | None:
    """valid, mean_error_m, frame_number, motive_time_s from format-2 hsa.Tracking."""
    a = np.frombuffer(joined, np.uint8)
    got = _fixed_numbers(a, n, 2, nl)
    if got is None:
        return None
    val, start, dot = got
    v_key, e_key, f_key, m_key = _TRACK_KEYS
    if not (_preceded_by(a, start[:, 0], e_key) and _preceded_by(a, start[:, 1], m_key)):
        return None
    f_lo = dot[:, 0] + _FIX_DIGITS + 1 + len(f_key)
    f_hi = start[:, 1] - len(m_key)
    if not _preceded_by(a, f_lo, f_key):
        return None
    fnum = _ints_between(a, f_lo, f_hi)
    if fnum is None:
        return None
    e0 = start[:, 0] - len(e_key)  # the ',' after "valid":true / "valid":false
    is_true = a[e0 - 4] == ord("t")
    if not (
        _preceded_by(a, e0[is_true], v_key + b"true")
        and _preceded_by(a, e0[~is_true], v_key + b"false")
    ):
        return None
    return is_true, val[:, 0], fnum, val[:, 1]


_SERVO_GAPS = L.keys(
    "hsa.ServoState", tuple(f"{f}.{i}" for f in ("theta_deg", "pulse_us") for i in range(4))
)
_MOVING_KEY = L.keys("hsa.ServoState", ("theta_deg.0", "moving"))[1]


def _fast_servo_state(
    joined: bytes, n: int, nl: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """(n, 8) theta + pulse and moving (n,) from format-2 hsa.ServoState bodies."""
    a = np.frombuffer(joined, np.uint8)
    got = _fixed_numbers(a, n, 8, nl)
    if got is None:
        return None
    val, start, dot = got
    if not _gaps_ok(a, start, dot, _SERVO_GAPS):
        return None
    after = dot[:, 7] + _FIX_DIGITS + 1  # ']' then ,"moving":
    key = _MOVING_KEY
    if int(after.max()) + len(key) >= a.size:
        return None
    if not _preceded_by(a, after + len(key), key):
        return None
    flag = a[after + len(key)]
    if not np.all((flag == ord("t")) | (flag == ord("f"))):
        return None
    return val, flag == ord("t")


def decode_poses(b: Bodies) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position (N,3), quaternion (N,4), ok (N,) bool from PoseInFrame bodies."""
    n = b.n
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, bool)
    joined = b.joined
    arr = _fast_poses(joined, n, b.nl)
    if arr is not None:
        return arr[:, :3], arr[:, 3:], np.ones(n, bool)  # fixed point: always finite
    # one regex pass over all bodies (fixed key order: this writer's, and Foxglove's own);
    # numpy converts the captured digit strings in C
    caps = _POSE_RE.findall(joined)
    if len(caps) == n:  # one match per body: the fixed layout this writer uses
        arr = _parse_floats(caps, 7)
        if arr is not None:
            ok = np.all(np.isfinite(arr), axis=1)
            return arr[:, :3], arr[:, 3:], ok
    pos = np.full((n, 3), np.nan)
    quat = np.full((n, 4), np.nan)
    for i, m in enumerate(_bulk_json(b.datas())):
        try:
            p, o = m["pose"]["position"], m["pose"]["orientation"]
            pos[i] = [_num_or_nan(p.get(k, 0.0)) for k in "xyz"]
            quat[i] = [_num_or_nan(o.get(k, 1.0 if k == "w" else 0.0)) for k in "xyzw"]
        except (TypeError, KeyError, AttributeError):
            pass
    ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1)
    return pos, quat, ok


def decode_tracking(b: Bodies) -> tuple[np.ndarray, ...]:
    """valid (N,) bool, mean_error_m (N,), frame_number (N,) int64, motive_time_s (N,)."""
    n = b.n
    joined = b.joined if n else b""
    fast = _fast_tracking(joined, n, b.nl) if n else None
    if fast is not None:
        return fast
    caps = _TRACK_RE.findall(joined) if n else []
    if len(caps) == n and n:
        cols = np.array(caps, dtype="S")  # (n, 4) byte strings, converted in C below
        nums = _parse_floats(cols[:, 1:], 3)
        fnum = nums[:, 1] if nums is not None else None
        if (
            nums is not None
            and fnum is not None
            and np.all(np.isfinite(fnum))
            and np.all(fnum == np.round(fnum))
        ):
            # null numbers are NaN here as in the general path; frame numbers must be ints
            return cols[:, 0] == b"true", nums[:, 0], fnum.astype(np.int64), nums[:, 2]
    valid = np.zeros(n, bool)
    err = np.full(n, np.nan)
    fnum = np.full(n, -1, np.int64)
    motive = np.full(n, np.nan)
    for i, m in enumerate(_bulk_json(b.datas()) if n else []):
        if not isinstance(m, dict):
            continue
        valid[i] = bool(m.get("valid", False))
        err[i] = _num_or_nan(m.get("mean_error_m"))
        f = m.get("frame_number")
        fnum[i] = f if isinstance(f, int) and not isinstance(f, bool) else -1
        motive[i] = _num_or_nan(m.get("motive_time_s"))
    return valid, err, fnum, motive


def _vector_rows(msgs: list[Any], key: str, n: int) -> np.ndarray:
    out = np.full((len(msgs), n), np.nan)
    for i, m in enumerate(msgs):
        v = m.get(key) if isinstance(m, dict) else None
        if isinstance(v, list) and len(v) == n:
            out[i] = [_num_or_nan(x) for x in v]
    return out


def decode_servo(b: Bodies, targets: bool) -> tuple[np.ndarray, ...]:
    """theta_deg (n, 4), pulse_us (n, 4), moving (n,) bool, speed_rpm (n,) from
    hsa.ServoState bodies (``targets`` False; speed NaN) or hsa.ServoTargets (moving
    False)."""
    n = b.n
    fast = None if targets or not n else _fast_servo_state(b.joined, n, b.nl)
    if fast is not None:
        return fast[0][:, :4], fast[0][:, 4:], fast[1], np.full(n, np.nan)
    # one regex pass over all bodies for this writer's fixed key order
    caps = (_SERVO_TARGETS_RE if targets else _SERVO_STATE_RE).findall(b.joined) if n else []
    if len(caps) == n and n:
        cols = np.array(caps, dtype="S")
        nums = _parse_floats(cols if targets else cols[:, :8], 9 if targets else 8)
        if nums is not None:
            if targets:
                return nums[:, :4], nums[:, 4:8], np.zeros(n, bool), nums[:, 8]
            return nums[:, :4], nums[:, 4:8], cols[:, 8] == b"true", np.full(n, np.nan)
    msgs = _bulk_json(b.datas())
    theta = _vector_rows(msgs, "theta_deg", 4)
    pulse = _vector_rows(msgs, "pulse_us", 4)
    if targets:
        moving = np.zeros(len(msgs), bool)
        speed = np.array(
            [_num_or_nan(m.get("speed_rpm")) if isinstance(m, dict) else math.nan for m in msgs],
            float,
        )
    else:
        moving = np.array(
            [bool(m.get("moving")) if isinstance(m, dict) else False for m in msgs], bool
        )
        speed = np.full(len(msgs), np.nan)
    return theta, pulse, moving, speed


def bulk_json(datas: list[bytes]) -> list[Any]:
    """Every body decoded (one json.loads of them all; None for one that is not JSON)."""
    return _bulk_json(datas)


__all__ = ["Bodies", "bulk_json", "decode_poses", "decode_servo", "decode_tracking"]
