"""The EPM pose line format (docs/live.md): one JSON object per line.

``{"t": 12.34, "position": [[x, y, z], ...], "axis": [[ax, ay, az], ...]}`` — t in s on
the host's monotonic clock, one position (m) and one unit magnetisation axis per EPM,
world frame, EPMs in the order of the rig's faces. Other keys are ignored.
``parse_pose_line`` returns an ``EpmPose`` or raises ``PoseLineError`` whose ``kind`` is a
short category (for the account) and whose message says exactly what is wrong; nothing
else escapes it. A line is refused before it is decoded if it is longer than
``MAX_LINE_BYTES`` or nested deeper than ``MAX_NESTING`` (so ``json.loads`` never recurses
far), and a number longer than ``MAX_NUMBER_CHARS`` is refused while it is parsed.
"""

import json
import math

import numpy as np

from magfg.live.readings import EpmPose
from magfg.io.recording import MAX_EPM_DISTANCE, UNIT_TOLERANCE

MAX_LINE_BYTES = 65536
MAX_NESTING = 8  # brackets and braces open at once; a valid line needs 3
MAX_NUMBER_CHARS = 40  # characters of one JSON number: more than any float64 needs


class PoseLineError(ValueError):
    """A line that is not a valid EPM pose; ``kind`` groups it in the account."""

    def __init__(self, kind, detail):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


def _vectors(obj, key, n_epms):
    value = obj.get(key)
    if value is None:
        raise PoseLineError("missing field", f"no {key!r}")
    if not isinstance(value, list) or not all(isinstance(row, list) for row in value):
        raise PoseLineError("bad field", f"{key!r} must be a list of [x, y, z] lists, one per EPM")
    if len(value) != n_epms:
        raise PoseLineError("wrong number of EPMs", f"{key!r} has {len(value)} EPM(s), expected {n_epms}")
    for j, row in enumerate(value):
        if len(row) != 3 or not all(isinstance(v, float) for v in row):
            raise PoseLineError("bad field", f"{key}[{j}] must be 3 numbers, got {json.dumps(row)[:60]}")
        if not all(math.isfinite(v) for v in row):
            raise PoseLineError("bad field", f"{key}[{j}] holds NaN or infinity")
    return np.array(value, dtype=float)


def _nesting(text):
    """Deepest nesting of [ and { in ``text`` outside strings (stops counting past ``MAX_NESTING``)."""
    depth = deepest = 0
    in_string = escaped = False
    for char in text:
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            deepest = max(deepest, depth)
            if deepest > MAX_NESTING:
                break
        elif char in "]}":
            depth -= 1
    return deepest


def _number(text):
    if len(text) > MAX_NUMBER_CHARS:
        raise PoseLineError("bad number", f"a number of {len(text)} characters (limit {MAX_NUMBER_CHARS})")
    value = float(text)
    if not math.isfinite(value):
        raise PoseLineError("bad number", f"{text} overflows a float64")
    return value


def _constant(name):
    raise PoseLineError("bad number", f"{name} is not a finite number")


def parse_pose_line(line, n_epms):
    """``EpmPose`` from one line (bytes or str, with or without the newline)."""
    try:
        return _parse(line, n_epms)
    except PoseLineError:
        raise
    except Exception as exc:  # a line must never stop the run: anything else is counted too
        raise PoseLineError("unreadable", f"{type(exc).__name__}: {str(exc)[:80]}") from None


def _parse(line, n_epms):
    if isinstance(line, str):
        line = line.encode("utf-8", "surrogatepass")
    if isinstance(line, bytes):
        if len(line) > MAX_LINE_BYTES:
            raise PoseLineError("line too long", f"{len(line)} bytes (limit {MAX_LINE_BYTES})")
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise PoseLineError("not UTF-8", str(exc)) from None
    if not line.strip():
        raise PoseLineError("empty line", "no JSON object")
    if line.count("[") + line.count("{") > MAX_NESTING and _nesting(line) > MAX_NESTING:
        raise PoseLineError("too deeply nested", f"more than {MAX_NESTING} levels of [ and {{ (limit {MAX_NESTING})")
    try:
        obj = json.loads(line, parse_int=_number, parse_float=_number, parse_constant=_constant)
    except json.JSONDecodeError as exc:
        raise PoseLineError("not JSON", f"{exc.msg} at column {exc.colno}") from None
    if not isinstance(obj, dict):
        raise PoseLineError("not a JSON object", f"got {type(obj).__name__}")
    t = obj.get("t")
    if t is None:
        raise PoseLineError("missing field", "no 't'")
    if not isinstance(t, float) or not math.isfinite(t):
        raise PoseLineError("bad field", f"'t' must be a finite number of seconds, got {json.dumps(t)[:40]}")
    position = _vectors(obj, "position", n_epms)
    axis = _vectors(obj, "axis", n_epms)
    with np.errstate(over="ignore"):
        far, norms = np.linalg.norm(position, axis=1).max(), np.linalg.norm(axis, axis=1)
    if far > MAX_EPM_DISTANCE:
        raise PoseLineError("implausible value", f"an EPM is {far:.3g} from the origin: positions must be in m (mm sent?)")
    if np.any(np.abs(norms - 1.0) > UNIT_TOLERANCE):
        raise PoseLineError("implausible value", f"axis norms {np.round(norms, 4).tolist()}, expected unit vectors")
    return EpmPose(float(t), position, axis / norms[:, None])


def format_pose_line(pose):
    """The line (str, with newline) for ``pose``: the inverse of ``parse_pose_line``."""
    return json.dumps({"t": pose.t, "position": pose.position.tolist(), "axis": pose.axis.tolist()}) + "\n"


class LineSplitter:
    """Reassembles lines from byte chunks; a line longer than ``MAX_LINE_BYTES`` is handed over
    once (cut, to be rejected as too long) and its remainder skipped up to the next newline."""

    def __init__(self):
        self._buffer = b""
        self._skipping = False  # inside the remainder of a line already handed over as too long

    def feed(self, chunk):
        """Complete lines (bytes, no newline) in ``chunk`` after what came before."""
        *lines, self._buffer = (self._buffer + chunk).split(b"\n")
        if self._skipping and lines:
            lines, self._skipping = lines[1:], False
        if self._skipping:
            self._buffer = b""
        elif len(self._buffer) > MAX_LINE_BYTES:
            lines.append(self._buffer)
            self._buffer, self._skipping = b"", True
        return lines

    def finish(self):
        """The last line if the stream ended without a newline."""
        rest, self._buffer = self._buffer, b""
        return [rest] if rest.strip() and not self._skipping else []
