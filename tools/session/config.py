"""The session file: one TOML file for a field session, overridden by command-line flags.

Sections (every key optional; defaults from :mod:`sectormap.firmware_iface.constants`):
``[radio]`` (the :class:`RadioConfig` fields), ``[sequence]`` (the sounding sequence),
``[session]`` (sweeps, duration, estimator method, accumulation), ``[calibration]``,
``[recording]``, ``[stream]`` (map-stream endpoints), ``[sim]`` (simulated scenario) and
``[[nodes]]`` (id, radio args, switch URL, pose). :func:`write_default` writes the
commented default file. Unknown keys and bad values raise :class:`ConfigError` naming the
dotted key (``radio.periods``) and the bad value.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sectormap.estimator import METHODS
from sectormap.estimator.evaluate import RELATIVE_POSE_MODES
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.tools.stream.schema import DEFAULT_MAP_ENDPOINT
from sectormap.tools.stream.schema import DEFAULT_MAP_SNAPSHOT_ENDPOINT as DEFAULT_SNAPSHOT_ENDPOINT

DEFAULT_SCENARIO = "paper-room"
SEQUENCE_KINDS = ("zc", "mls", "golay")  # as sectormap.dsp.sequences
SESSION_NODE_IDS = (1, 2)  # a session has node 1 (the map's frame) and node 2
SIM_DEFAULT_SWEEPS = 10  # sweeps per node of a simulated session that sets no limit
ESTIMATOR_METHODS = METHODS  # the session file's session.method


@dataclass(frozen=True)
class NodeConfig:
    """One node: id, transceiver args string, switch URL, pose in node 1's frame.

    ``pose`` is ``(x_m, y_m, heading_deg)`` or ``None`` (simulated nodes take theirs from the
    scenario; real nodes must give one). Node 1's ``heading_deg`` may be ``None``
    (``"unknown"`` in the file): the room's orientation is unknown, the estimator finds it,
    and node 2's pose is given relative to node 1 (in node 1's own frame). Node 2's whole
    pose may then be unknown too (``pose = "unknown"``, :data:`UNKNOWN_POSE`): all three
    ``None``, found by the estimator.
    """

    id: int
    radio: str = ""
    switch: str = ""
    pose: tuple[float | None, float | None, float | None] | None = None
    calibration: str = ""  # this node's calibration file ("" = calibration.path or measure)


@dataclass(frozen=True)
class SessionConfig:
    """The whole session file, validated. ``to_dict()`` is what a recording stores."""

    radio: RadioConfig = field(default_factory=RadioConfig)
    sequence: dict = field(default_factory=lambda: {"kind": "zc", "root": k.DEFAULT_ZC_ROOT})
    nodes: tuple[NodeConfig, ...] = ()
    sweeps: int | None = None  # 0 = until --duration or Ctrl-C; None: not set (the
    #   simulated radio then runs SIM_DEFAULT_SWEEPS, real nodes until stopped)
    duration_s: float = 0.0  # 0 = no time limit
    method: str = "robust"
    accumulate: bool = False  # on-device accumulation (ci32 captures)
    calibration_path: str = ""
    calibration_run: bool = False
    recording_path: str = ""
    recording_durable: bool = True
    recording_sweeps_per_segment: int = 256
    recording_derived_flush_sweeps: int = 16
    stream_enabled: bool = True
    stream_map_endpoint: str = DEFAULT_MAP_ENDPOINT
    stream_snapshot_endpoint: str = DEFAULT_SNAPSHOT_ENDPOINT
    sim_scenario: str = DEFAULT_SCENARIO
    sim_pair: int = 0
    sim_seed: int = 0
    sim_headings: str | float | None = None  # None: the scene's; "random" or deg: turned
    # None: node 2's pose relative to node 1 given; "unknown" or "guess" (RELATIVE_POSE_MODES,
    # with sim_headings): unknown to the estimator, "guess" with a seeded coarse guess
    sim_relative_pose: str | None = None

    def to_dict(self) -> dict:
        """The nested TOML layout as a JSON-ready dict (round-trips through from_dict)."""
        return {
            "radio": dataclasses.asdict(self.radio),
            "sequence": dict(self.sequence),
            "session": {**({"sweeps": self.sweeps} if self.sweeps is not None else {}),
                        "duration_s": self.duration_s, "method": self.method,
                        "accumulate": self.accumulate},
            "calibration": {"path": self.calibration_path, "run": self.calibration_run},
            "recording": {"path": self.recording_path, "durable": self.recording_durable,
                          "sweeps_per_segment": self.recording_sweeps_per_segment,
                          "derived_flush_sweeps": self.recording_derived_flush_sweeps},
            "stream": {"enabled": self.stream_enabled,
                       "map_endpoint": self.stream_map_endpoint,
                       "snapshot_endpoint": self.stream_snapshot_endpoint},
            "sim": {"scenario": self.sim_scenario, "pair": self.sim_pair,
                    "seed": self.sim_seed,
                    **({"headings": self.sim_headings} if self.sim_headings is not None
                       else {}),
                    **({"relative_pose": self.sim_relative_pose}
                       if self.sim_relative_pose is not None else {})},
            "nodes": [{"id": n.id, "radio": n.radio, "switch": n.switch,
                       "calibration": n.calibration,
                       **({"pose": pose_to_list(n.pose)} if n.pose is not None else {})}
                      for n in self.nodes],
        }


# --- validation helpers -------------------------------------------------------------------
def _bad(key: str, value: Any, want: str) -> ConfigError:
    return ConfigError(f"session config: {key} must be {want}, got {value!r}", key=key,
                       value=value)


def _int(d: dict, key: str, prefix: str, default: int, minimum: int = 0) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise _bad(f"{prefix}{key}", v, f"an integer >= {minimum}")
    return v


def _float(d: dict, key: str, prefix: str, default: float, minimum: float | None = None) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or \
            (minimum is not None and v < minimum):
        want = "a finite number" + (f" >= {minimum:g}" if minimum is not None else "")
        raise _bad(f"{prefix}{key}", v, want)
    return float(v)


def _bool(d: dict, key: str, prefix: str, default: bool) -> bool:
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise _bad(f"{prefix}{key}", v, "true or false")
    return v


def _str(d: dict, key: str, prefix: str, default: str, choices: tuple[str, ...] = ()) -> str:
    v = d.get(key, default)
    if not isinstance(v, str):
        raise _bad(f"{prefix}{key}", v, "a string")
    if choices and v not in choices:
        raise _bad(f"{prefix}{key}", v, "one of " + ", ".join(repr(c) for c in choices))
    return v


def _endpoint(d: dict, key: str, prefix: str, default: str) -> str:
    v = _str(d, key, prefix, default)
    if "://" not in v:
        raise _bad(f"{prefix}{key}", v, "a ZeroMQ endpoint like tcp://127.0.0.1:5560")
    return v


def _table(d: dict, key: str) -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise _bad(key, v, "a table")
    return v


def _no_unknown(d: dict, allowed: set[str] | tuple[str, ...], prefix: str) -> None:
    for key in d:
        if key not in allowed:
            raise ConfigError(f"session config: unknown key {prefix}{key} (known: "
                              f"{', '.join(sorted(allowed))})", key=f"{prefix}{key}",
                              value=d[key])


_RADIO_FIELDS = tuple(f.name for f in dataclasses.fields(RadioConfig))
_RADIO_INT_MINIMUM = {"discard_periods": 0}  # the other integer radio fields are >= 1


def positive_int(text: str) -> int:
    """``argparse`` type of a count that must be >= 1 (``--sweeps``): the error names the
    value."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value
TOP_KEYS = ("radio", "sequence", "session", "calibration", "recording", "stream", "sim",
             "nodes")


def _radio(d: dict) -> RadioConfig:
    _no_unknown(d, _RADIO_FIELDS, "radio.")
    defaults = RadioConfig()
    values = {}
    for name in _RADIO_FIELDS:
        default = getattr(defaults, name)
        if isinstance(default, int):  # sequence_length and periods >= 1, discard >= 0
            values[name] = _int(d, name, "radio.", default,
                                minimum=_RADIO_INT_MINIMUM.get(name, 1))
        else:
            values[name] = _float(d, name, "radio.", default)
    try:
        return RadioConfig(**values)
    except ConfigError as exc:
        key = f"radio.{exc.key}" if exc.key else "radio"
        raise ConfigError(f"session config: {exc}", key=key, value=exc.value) from exc


def _sequence(d: dict) -> dict:
    """The ``[sequence]`` table as the DSP's ``SequenceSpec.to_dict()`` layout (no length
    means the radio's ``sequence_length``)."""
    _no_unknown(d, ("kind", "length", "root", "taps", "member"), "sequence.")
    out: dict[str, Any] = {"kind": _str(d, "kind", "sequence.", "zc", SEQUENCE_KINDS)}
    if "length" in d:
        out["length"] = _int(d, "length", "sequence.", 0, minimum=2)
    allowed = {"zc": "root", "mls": "taps", "golay": "member"}[out["kind"]]
    for key in ("root", "taps", "member"):
        if key in d and key != allowed:
            raise _bad(f"sequence.{key}", d[key], f"absent for kind = {out['kind']!r}")
    if out["kind"] == "zc":
        out["root"] = _int(d, "root", "sequence.", k.DEFAULT_ZC_ROOT, minimum=1)
    elif out["kind"] == "mls" and "taps" in d:
        taps = d["taps"]
        if not isinstance(taps, list) or not all(
                isinstance(t, int) and not isinstance(t, bool) and t >= 1 for t in taps):
            raise _bad("sequence.taps", taps, "a list of positive integers")
        out["taps"] = list(taps)
    elif out["kind"] == "golay":
        out["member"] = _str(d, "member", "sequence.", "a", ("a", "b"))
    return out


UNKNOWN_HEADING = "unknown"  # node 1's heading in a pose: the room's orientation unknown
UNKNOWN_POSE = UNKNOWN_HEADING  # node 2's whole pose: unknown relative to node 1 (found)
POSE_UNKNOWN = (None, None, None)  # NodeConfig.pose of a pose given as UNKNOWN_POSE


def pose_to_list(pose: tuple[float | None, float | None, float | None]) -> list | str:
    """A node's pose as the session file writes it (``"unknown"`` for a heading None,
    ``"unknown"`` instead of the list for a pose wholly unknown)."""
    if tuple(pose) == POSE_UNKNOWN:
        return UNKNOWN_POSE
    x, y, h = pose
    return [x, y, UNKNOWN_HEADING if h is None else h]


def _finite_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _pose(v: Any, key: str) -> tuple[float | None, float | None, float | None] | None:
    """``[x, y]`` (heading 0: wall-aligned, as always), ``[x, y, heading]``,
    ``[x, y, "unknown"]`` (heading None) or ``"unknown"`` (:data:`POSE_UNKNOWN`; whose
    node may have it is checked by the caller)."""
    if v is None:
        return None
    if v == UNKNOWN_POSE:
        return POSE_UNKNOWN
    if not isinstance(v, list | tuple) or len(v) not in (2, 3) or not all(
            _finite_number(x) for x in v[:2]) or (
            len(v) == 3 and not (_finite_number(v[2]) or v[2] == UNKNOWN_HEADING)):
        raise _bad(key, v, f"[x_m, y_m], [x_m, y_m, heading_deg] (finite numbers), "
                           f"[x_m, y_m, {UNKNOWN_HEADING!r}] or {UNKNOWN_POSE!r} (node 2)")
    if len(v) == 2:
        return (float(v[0]), float(v[1]), 0.0)
    return (float(v[0]), float(v[1]), None if v[2] == UNKNOWN_HEADING else float(v[2]))


def _nodes(v: Any) -> tuple[NodeConfig, ...]:
    if not isinstance(v, list):
        raise _bad("nodes", v, "an array of tables ([[nodes]])")
    out: list[NodeConfig] = []
    for i, n in enumerate(v):
        prefix = f"nodes[{i}]."
        if not isinstance(n, dict):
            raise _bad(f"nodes[{i}]", n, "a table")
        _no_unknown(n, ("id", "radio", "switch", "pose", "calibration"), prefix)
        node_id = _int(n, "id", prefix, i + 1, minimum=1)
        if node_id not in SESSION_NODE_IDS:
            raise _bad(f"{prefix}id", node_id, "1 or 2 (a session has node 1, whose frame "
                       "the map is in, and node 2)")
        if any(o.id == node_id for o in out):
            raise _bad(f"{prefix}id", node_id, "unique among the nodes")
        pose = _pose(n.get("pose"), f"{prefix}pose")
        if pose == POSE_UNKNOWN and node_id == 1:
            raise ConfigError(
                f"session config: {prefix}pose (node 1) is {UNKNOWN_POSE!r}: node 1's pose "
                f"can never be unknown (the map is in its frame); give [0.0, 0.0, "
                f"{UNKNOWN_HEADING!r}] for an unknown room orientation",
                key=f"{prefix}pose", value=n.get("pose"))
        if pose is not None and pose != POSE_UNKNOWN and pose[2] is None and node_id != 1:
            raise ConfigError(
                f"session config: {prefix}pose (node {node_id}) has heading "
                f"{UNKNOWN_HEADING!r}, {n.get('pose')!r}: only node 1's heading may be "
                f"unknown (the room's orientation); give node {node_id}'s heading relative "
                f"to node 1", key=f"{prefix}pose", value=n.get("pose"))
        out.append(NodeConfig(id=node_id, radio=_str(n, "radio", prefix, ""),
                              switch=_str(n, "switch", prefix, ""), pose=pose,
                              calibration=_str(n, "calibration", prefix, "")))
    node1 = next((o for o in out if o.id == 1), None)
    for i, o in enumerate(out):
        if o.pose == POSE_UNKNOWN and (node1 is None or node1.pose is None
                                       or node1.pose[2] is not None):
            raise ConfigError(
                f"session config: nodes[{i}].pose (node {o.id}) is {UNKNOWN_POSE!r}: node "
                f"2's pose may be unknown only with node 1's heading unknown too (node 1's "
                f"pose = [0.0, 0.0, {UNKNOWN_HEADING!r}])", key=f"nodes[{i}].pose",
                value=UNKNOWN_POSE)
    return tuple(out)


HEADING_MODES = ("random",)  # sim.headings: "random", a number (deg) or absent


def _headings(d: dict, key: str, prefix: str) -> str | float | None:
    """``sim.headings``: ``"random"`` (each node uniform in [0, 360), seeded by the seed
    and pair) or a number (both nodes at that heading, deg); absent: the scene's."""
    if key not in d:
        return None
    v = d[key]
    if v in HEADING_MODES:
        return v
    if _finite_number(v):
        return float(v)
    raise _bad(f"{prefix}{key}", v, "'random' or a heading in degrees (a finite number)")


def _relative_pose(d: dict, prefix: str, headings: str | float | None) -> str | None:
    """``sim.relative_pose``: ``"unknown"`` or ``"guess"`` (:data:`RELATIVE_POSE_MODES`),
    only with ``sim.headings`` (node 1's heading must be unknown too); absent: given."""
    if "relative_pose" not in d:
        return None
    v = _str(d, "relative_pose", prefix, "", RELATIVE_POSE_MODES)
    if headings is None:
        raise ConfigError(f"session config: {prefix}relative_pose = {v!r} (--relative-pose) "
                          f"needs {prefix}headings (--headings): node 2's pose can be unknown "
                          f"only with node 1's heading unknown too",
                          key=f"{prefix}relative_pose", value=v)
    return v


def from_dict(d: dict) -> SessionConfig:
    """Validate a nested dict (the TOML layout) into a :class:`SessionConfig`."""
    if not isinstance(d, dict):
        raise _bad("(top level)", d, "a table")
    _no_unknown(d, TOP_KEYS, "")
    session = _table(d, "session")
    _no_unknown(session, ("sweeps", "duration_s", "method", "accumulate"), "session.")
    cal = _table(d, "calibration")
    _no_unknown(cal, ("path", "run"), "calibration.")
    rec = _table(d, "recording")
    _no_unknown(rec, ("path", "durable", "sweeps_per_segment", "derived_flush_sweeps"),
                "recording.")
    stream = _table(d, "stream")
    _no_unknown(stream, ("enabled", "map_endpoint", "snapshot_endpoint"), "stream.")
    sim = _table(d, "sim")
    _no_unknown(sim, ("scenario", "pair", "seed", "headings", "relative_pose"), "sim.")
    headings = _headings(sim, "headings", "sim.")
    return SessionConfig(
        radio=_radio(_table(d, "radio")),
        sequence=_sequence(_table(d, "sequence")),
        nodes=_nodes(d.get("nodes", [])),
        sweeps=_int(session, "sweeps", "session.", 0) if "sweeps" in session else None,
        duration_s=_float(session, "duration_s", "session.", 0.0, minimum=0.0),
        method=_str(session, "method", "session.", "robust", ESTIMATOR_METHODS),
        accumulate=_bool(session, "accumulate", "session.", False),
        calibration_path=_str(cal, "path", "calibration.", ""),
        calibration_run=_bool(cal, "run", "calibration.", False),
        recording_path=_str(rec, "path", "recording.", ""),
        recording_durable=_bool(rec, "durable", "recording.", True),
        recording_sweeps_per_segment=_int(rec, "sweeps_per_segment", "recording.", 256,
                                          minimum=1),
        recording_derived_flush_sweeps=_int(rec, "derived_flush_sweeps", "recording.", 16,
                                            minimum=1),
        stream_enabled=_bool(stream, "enabled", "stream.", True),
        stream_map_endpoint=_endpoint(stream, "map_endpoint", "stream.",
                                      DEFAULT_MAP_ENDPOINT),
        stream_snapshot_endpoint=_endpoint(stream, "snapshot_endpoint", "stream.",
                                           DEFAULT_SNAPSHOT_ENDPOINT),
        sim_scenario=_str(sim, "scenario", "sim.", DEFAULT_SCENARIO),
        sim_pair=_int(sim, "pair", "sim.", 0),
        sim_seed=_int(sim, "seed", "sim.", 0),
        sim_headings=headings,
        sim_relative_pose=_relative_pose(sim, "sim.", headings),
    )


def load(path: str | os.PathLike) -> SessionConfig:
    """Read and validate a TOML session file; errors name the file, key and value."""
    p = Path(path)
    try:
        with open(p, "rb") as fp:
            data = tomllib.load(fp)
    except FileNotFoundError as exc:
        raise ConfigError(f"session config {p} does not exist", key="config",
                          value=str(p)) from exc
    except OSError as exc:
        raise ConfigError(f"cannot read session config {p}: {exc.strerror or exc}",
                          key="config", value=str(p)) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"session config {p} is not valid TOML: {exc}", key="config",
                          value=str(p)) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"session config {p} is not UTF-8 text (byte {exc.start}); TOML "
                          f"files are UTF-8", key="config", value=str(p)) from exc
    try:
        return from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}", key=exc.key, value=exc.value) from exc


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``KEY=VALUE`` (VALUE in TOML syntax; bare words are strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value", key=text)
    key, raw = (s.strip() for s in text.split("=", 1))
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def with_overrides(config: SessionConfig, overrides: dict[str, Any]) -> SessionConfig:
    """Apply dotted-key overrides (``{"radio.periods": 16}``) and validate the result.

    ``None`` values are skipped, so unset command-line flags leave the file's value.
    """
    d = config.to_dict()
    new_kind = overrides.get("sequence.kind")
    if new_kind is not None and new_kind != d["sequence"].get("kind"):
        # the kind-specific keys of the old kind do not carry over to a new kind
        for key in ("root", "taps", "member"):
            d["sequence"].pop(key, None)
    for key, value in overrides.items():
        if value is None:
            continue
        parts = key.split(".")
        if parts[0] == "nodes":
            if not isinstance(value, list):
                raise _bad("nodes", value, "a list of node tables")
            d["nodes"] = value
            continue
        if len(parts) != 2 or parts[0] not in TOP_KEYS:
            raise ConfigError(f"unknown setting {key!r} (use section.key, sections: "
                              f"{', '.join(TOP_KEYS)})", key=key, value=value)
        if isinstance(value, tuple):
            value = list(value)
        d[parts[0]][parts[1]] = value
    return from_dict(d)


DEFAULT_TOML = f"""\
# sectormap session file. Every key is optional; command-line flags override it
# (e.g. `sectormap survey --config this.toml --sweeps 50 --set radio.periods=16`).

[radio]
carrier_hz = {k.DEFAULT_CARRIER_HZ!r}        # carrier frequency (Hz)
sample_rate_hz = {k.DEFAULT_SAMPLE_RATE_HZ!r}     # complex sample rate (Hz)
bandwidth_hz = {k.DEFAULT_BANDWIDTH_HZ!r}       # RF bandwidth (Hz), <= sample rate
tx_power_dbm = {k.DEFAULT_TX_POWER_DBM!r}           # transmit power (dBm)
rx_gain_db = {k.DEFAULT_RX_GAIN_DB!r}             # receive gain (dB)
noise_figure_db = {k.DEFAULT_NOISE_FIGURE_DB!r}         # receiver noise figure (dB)
sequence_length = {k.DEFAULT_SEQUENCE_LENGTH}        # sounding period N (samples)
periods = {k.DEFAULT_PERIODS}                  # averaged periods M per sector dwell
discard_periods = {k.DEFAULT_DISCARD_PERIODS}           # periods dropped after each sector switch

[sequence]
kind = "zc"                    # zc (Zadoff-Chu) | mls | golay; length = radio.sequence_length
root = {k.DEFAULT_ZC_ROOT}                       # Zadoff-Chu root (zc only; mls: taps = [..], golay: member = "a")

[session]
# sweeps = 0                   # sweeps per node; 0 = until duration_s or Ctrl-C; unset:
                               # {SIM_DEFAULT_SWEEPS} on the simulated radio, until stopped on real
duration_s = 0.0               # session length (s); 0 = no limit
method = "robust"              # estimator: robust | paper
accumulate = false             # on-device accumulation (ci32 captures, 1/M of the USB traffic)

[calibration]
path = ""                      # calibration file for nodes without their own; "" = none
run = false                    # measure a calibration before the session (always done for
                               # simulated nodes that have no calibration file)

[recording]
path = ""                      # recording directory (must not exist); "" = do not record
durable = true                 # fsync after every sweep (survives power loss, not only kill)
sweeps_per_segment = 256       # sweeps per SigMF file before a new segment starts
derived_flush_sweeps = 16      # processed sweeps buffered per derived-data chunk

[stream]
enabled = true                 # publish the map stream (ZeroMQ, loopback by default)
map_endpoint = "{DEFAULT_MAP_ENDPOINT}"
snapshot_endpoint = "{DEFAULT_SNAPSHOT_ENDPOINT}"

[sim]
scenario = "{DEFAULT_SCENARIO}"         # simulated scenario name or scene file
pair = 0                       # node-pair placement of the scenario
seed = 0                       # noise seed
# headings = "random"          # turn the simulated nodes: "random" (seeded) or degrees;
                               # the estimator then gets node 2's pose relative to node 1
# relative_pose = "unknown"    # with headings: node 2's pose unknown to the estimator too
                               # (found); "guess": with a seeded coarse guess of it

# Nodes. With no [[nodes]] tables both nodes are the simulated pair of [sim] (as written
# here: the file runs on the simulated radio). For real nodes, one table each, e.g.:
# [[nodes]]
# id = 1                                # node 1: the map is in its frame
# radio = "usb:serial=ABC123"           # transceiver args (`sectormap probe` lists them)
# switch = "/dev/ttyUSB0"               # SP8T switch: serial port/URL, mcl-usb:serial=..., http://, telnet://
# pose = [0.0, 0.0, 0.0]                # [x_m, y_m, heading_deg] in node 1's frame
#                                       # ([x_m, y_m] = heading 0; [0.0, 0.0, "unknown"]:
#                                       # the room's orientation unknown, found by the
#                                       # estimator; node 2's pose then relative to node 1,
#                                       # or node 2's pose = "unknown": found too)
# calibration = "node1-cal.json"        # optional (`sectormap calibrate`)
#
# [[nodes]]
# id = 2
# radio = "usb:serial=DEF456"
# switch = "/dev/ttyUSB1"
# pose = [1.5, -3.0, 0.0]
"""


def write_default(path: str | os.PathLike) -> Path:
    """Write the commented default session file; refuse to overwrite an existing file."""
    p = Path(path)
    try:
        with open(p, "x", encoding="utf-8") as fp:
            fp.write(DEFAULT_TOML)
    except FileExistsError as exc:
        raise ConfigError(f"{p} already exists; not overwriting it", key="write_config",
                          value=str(p)) from exc
    except OSError as exc:
        raise ConfigError(f"cannot write {p}: {exc.strerror or exc}", key="write_config",
                          value=str(p)) from exc
    return p
