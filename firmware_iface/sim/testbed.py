"""The simulated bench: named simulated nodes (transceiver + switch) on one pyusb bus.

A :class:`SimNode` couples a :class:`.usb_device.SimTransceiverFirmware` and a
:class:`.switch_device.SwitchModel` that share one :class:`.faults.FaultPlan` and one
physical state: the transceiver synthesises the antenna the switch has selected. All
simulated transceivers of the process sit on one :class:`.usb_device.SimUsbBackend`
(:func:`usb_backend`), which the host driver searches like a libusb bus; the switches are
found by the ``sp8tsim://<name>`` URL handler (:func:`find_switch`). Every switch is also on
the simulated USB bus of Mini-Circuits HID switches (:func:`hid_backend`, addressed
``mcl-sim:serial=<serial>``), and :meth:`SimNode.switch_address` serves it on any other
transport on demand (a pty, an HTTP or a Telnet server on 127.0.0.1), each kept until the
node is removed.

The device args string ``sim:scenario=paper-room,pair=0,node=1,serial=SIM0001`` creates
(or reuses) the node with those parameters; see :func:`node_from_args`.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, field

import numpy as np

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.firmware_iface.sim.faults import FaultPlan
from sectormap.firmware_iface.sim.hid_device import SimHidBackend, SimHidSwitch
from sectormap.firmware_iface.sim.switch_device import SwitchModel
from sectormap.firmware_iface.sim.usb_device import (
    NoiseSynthesiser,
    SimTransceiverFirmware,
    SimUsbBackend,
    Synthesiser,
)

log = logging.getLogger(__name__)

DEFAULT_SCENARIO = "paper-room"
NOISE_SCENARIO = "noise"  # no channel model: noise only (fast driver tests, probe)
SIM_ARG_KEYS = ("scenario", "pair", "node", "serial", "name", "seed", "api", "realtime",
                "headings")

_lock = threading.RLock()
_backend: SimUsbBackend | None = None
_hid_backend: SimHidBackend | None = None
_nodes: dict[str, SimNode] = {}
_servers: dict[tuple[str, str], object] = {}  # (node name, transport) -> running server
SWITCH_TRANSPORTS = ("sp8tsim", "pty", "hid", "http", "telnet")


class ChannelSynthesiser:
    """Synthesiser backed by the channel simulator, one instance per radio setting."""

    def __init__(self, scenario: str, pair: int, node: int, seed: int,
                 headings_deg: tuple[float, float] | None = None) -> None:
        from sectormap.firmware_iface.sim.scene import load_scene
        self.scenario = scenario
        self.pair, self.node, self.seed = pair, node, seed
        self.headings_deg = headings_deg  # the pair's nodes turned (None: the scene's)
        # loaded and checked now, so a bad scenario or pair fails when the node is created
        # (SceneError, a ConfigError), not in the middle of the first capture
        self._scene = load_scene(scenario)
        self._scene.pair(pair)
        self._sims: dict[tuple, object] = {}
        self._lock = threading.Lock()
        # the channel of the power-up settings is built with the node (a second or so): a
        # capture never waits for it, as a radio's first dwell does not wait for its
        # synthesiser; other settings are built when a sequence is loaded (prepare)
        self.simulator(RadioConfig())

    @property
    def scene(self):
        """The node's scene."""
        return self._scene

    def simulator(self, radio: RadioConfig):
        """The ChannelSimulator for ``radio`` (built once per setting)."""
        from sectormap.firmware_iface.sim.channel import ChannelSimulator
        key = (radio.carrier_hz, radio.sample_rate_hz, radio.bandwidth_hz, radio.tx_power_dbm,
               radio.rx_gain_db, radio.sequence_length)
        with self._lock:
            sim = self._sims.get(key)
            if sim is None:
                sim = ChannelSimulator(self.scene, radio=radio, pair=self.pair,
                                       node=self.node, seed=self.seed,
                                       headings_deg=self.headings_deg)
                self._sims = {key: sim}
        return sim

    def prepare(self, radio: RadioConfig) -> None:
        """Build the channel of ``radio`` in the background (the firmware calls this when
        a sequence is loaded, so the first capture of new settings does not pay for it)."""
        threading.Thread(target=self.simulator, args=(radio,), daemon=True,
                         name=f"sim-channel-{self.node}").start()

    def __call__(self, radio: RadioConfig, tx_period: np.ndarray, sector: int | None,
                 n_periods: int, start_sample: int) -> tuple[np.ndarray, bool]:
        res = self.simulator(radio).dwell(tx_period, sector, n_periods,
                                          start_sample=start_sample)
        return res.iq, bool(res.clipped)


@dataclass
class SimNode:
    """One simulated node: the transceiver firmware and the switch of the same unit."""

    name: str
    serial: str
    scenario: str
    pair: int
    node: int
    seed: int
    firmware: SimTransceiverFirmware
    switch: SwitchModel
    faults: FaultPlan = field(default_factory=FaultPlan)
    headings_deg: tuple[float, float] | None = None  # the pair's nodes turned to these

    @property
    def radio_args(self) -> str:
        """The args string that opens this node's transceiver."""
        return (f"sim:scenario={self.scenario},pair={self.pair},node={self.node},"
                f"serial={self.serial},name={self.name}" +
                (f",headings={format_headings(self.headings_deg)}"
                 if self.headings_deg is not None else ""))

    @property
    def switch_url(self) -> str:
        """The pyserial URL of this node's switch."""
        return f"sp8tsim://{self.name}"

    def switch_address(self, transport: str = "sp8tsim") -> str:
        """The address of this node's switch on ``transport`` (one of
        :data:`SWITCH_TRANSPORTS`), serving it there first if needed."""
        return serve_switch(self.name, transport)


def usb_backend() -> SimUsbBackend:
    """The process-wide simulated USB bus."""
    global _backend
    with _lock:
        if _backend is None:
            _backend = SimUsbBackend()
        return _backend


def hid_backend() -> SimHidBackend:
    """The process-wide simulated USB bus of Mini-Circuits HID switches."""
    global _hid_backend
    with _lock:
        if _hid_backend is None:
            _hid_backend = SimHidBackend()
        return _hid_backend


def serve_switch(key: str, transport: str) -> str:
    """Serve node ``key``'s switch on ``transport`` (once) and return its address."""
    with _lock:
        sim_node = get_node(key)
        if sim_node is None:
            raise ConfigError(f"no simulated node {key!r}", key="node", value=key)
        if transport == "sp8tsim":
            return sim_node.switch_url
        if transport == "hid":
            return f"mcl-sim:serial={sim_node.serial}"
        server = _servers.get((sim_node.name, transport))
        if server is None:
            if transport == "pty":
                import tempfile

                from sectormap.firmware_iface.sim.switch_device import PtySwitch
                link = f"{tempfile.mkdtemp(prefix='sectormap-pty-')}/switch-{sim_node.serial}"
                server = PtySwitch(sim_node.switch, link=link)
            elif transport in ("http", "telnet"):
                from sectormap.firmware_iface.sim.switch_net import SERVERS
                server = SERVERS[transport](sim_node.switch)
            else:
                raise ConfigError(f"switch transport must be one of {SWITCH_TRANSPORTS}, got "
                                  f"{transport!r}", key="transport", value=transport)
            _servers[(sim_node.name, transport)] = server
        return server.port if transport == "pty" else server.url  # type: ignore[attr-defined]


def format_headings(headings_deg: tuple[float, float]) -> str:
    """The ``headings=`` value of ``sim:`` args: node 1's and node 2's heading (deg, CCW
    from the room's +x), ``H1/H2``, each in Python's shortest round-trip repr."""
    return f"{float(headings_deg[0])!r}/{float(headings_deg[1])!r}"


def parse_headings(text: str) -> tuple[float, float]:
    """``H1/H2`` (deg) of ``sim:`` args → the two headings; :class:`ConfigError` otherwise."""
    parts = text.split("/")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"sim: headings must be H1/H2, node 1's and node 2's heading in "
                          f"degrees (finite numbers), got {text!r}", key="headings",
                          value=text)
    return values  # type: ignore[return-value]


def create_node(*, scenario: str = DEFAULT_SCENARIO, pair: int = 0, node: int = 1,
                serial: str | None = None, name: str | None = None, seed: int = 0,
                api_version: int = p.API_VERSION, synthesiser: Synthesiser | None = None,
                faults: FaultPlan | None = None, switch_baudrate: int | None = p.SWITCH_BAUDRATE,
                realtime: bool = True, frame_max_samples: int = p.DEFAULT_FRAME_MAX_SAMPLES,
                replace: bool = False,
                headings_deg: tuple[float, float] | None = None) -> SimNode:
    """Create a simulated node and plug its transceiver into :func:`usb_backend`.

    ``headings_deg``: the pair's nodes turned to these headings (node 1's, node 2's; deg,
    CCW from the room's +x) instead of the scene's.
    ``scenario="noise"`` (or an explicit ``synthesiser``) needs no channel model. With
    ``replace`` an existing node of the same name or serial is unplugged and replaced;
    otherwise an existing one is returned unchanged.
    """
    if node not in (1, 2):
        raise ConfigError(f"sim node must be 1 or 2, got {node!r}", key="node", value=node)
    with _lock:
        existing = _find_by_serial(serial) if serial else None
        if existing is None and name in _nodes:
            existing = _nodes[name]
        if existing is None and serial is None and name is None:
            existing = _nodes.get(f"node{node}")
        if existing is not None and not replace:
            return existing
        if existing is not None:
            remove_node(existing.name)
        serial = serial or f"SIM{pair:02d}{node:02d}"
        name = name or (f"node{node}" if f"node{node}" not in _nodes else serial)
        if name in _nodes:
            raise ConfigError(f"simulated node name {name!r} is taken by serial "
                              f"{_nodes[name].serial}", key="name", value=name)
        faults = faults if faults is not None else FaultPlan()
        if synthesiser is None:
            synthesiser = (NoiseSynthesiser(seed=seed) if scenario == NOISE_SCENARIO
                           else ChannelSynthesiser(scenario, pair, node, seed, headings_deg))
        switch = SwitchModel(serial, faults=faults, baudrate=switch_baudrate)
        fw = SimTransceiverFirmware(serial, switch=switch, synthesiser=synthesiser,
                                    faults=faults, api_version=api_version, realtime=realtime,
                                    frame_max_samples=frame_max_samples)
        sim_node = SimNode(name, serial, scenario, pair, node, seed, fw, switch, faults,
                           headings_deg)
        _nodes[name] = sim_node
        usb_backend().attach(fw)
        hid_backend().attach(SimHidSwitch(switch))
        return sim_node


def _find_by_serial(serial: str) -> SimNode | None:
    return next((n for n in _nodes.values() if n.serial == serial), None)


def get_node(key: str) -> SimNode | None:
    """The simulated node with this name or serial, or ``None``."""
    with _lock:
        return _nodes.get(key) or _find_by_serial(key)


def find_switch(key: str) -> SwitchModel | None:
    """The switch model of node ``key`` (name or serial); ``node1``/``node2`` are created
    with default parameters when missing."""
    with _lock:
        sim_node = get_node(key)
        if sim_node is None and key in ("node1", "node2"):
            sim_node = create_node(node=int(key[-1]))
        return sim_node.switch if sim_node else None


def remove_node(key: str) -> None:
    """Unplug and forget the simulated node ``key`` (name or serial)."""
    with _lock:
        sim_node = get_node(key)
        if sim_node is None:
            return
        del _nodes[sim_node.name]
        usb_backend().detach(sim_node.firmware)
        hid = hid_backend().find(sim_node.switch)
        if hid is not None:
            hid_backend().detach(hid)
        for (name, transport) in [k for k in _servers if k[0] == sim_node.name]:
            server = _servers.pop((name, transport))
            try:
                server.close()  # type: ignore[attr-defined]
            except OSError as exc:
                log.debug("closing the %s switch of %s failed: %s", transport, name, exc)


def reset() -> None:
    """Remove every simulated node (for tests)."""
    with _lock:
        for name in list(_nodes):
            remove_node(name)


def nodes() -> list[SimNode]:
    with _lock:
        return list(_nodes.values())


def _reused_node(params: dict[str, str], pair: int, node: int, seed: int,
                 api: int, headings: tuple[float, float] | None = None) -> SimNode | None:
    """The existing node ``sim:`` args address (by serial, name or ``node<node>``), after
    checking that every parameter the args give agrees with it (:class:`ConfigError`)."""
    with _lock:
        serial, name = params.get("serial"), params.get("name")
        existing = _find_by_serial(serial) if serial else None
        if existing is None and name:
            existing = _nodes.get(name)
        if existing is None and not serial and not name:
            existing = _nodes.get(f"node{node}")
        if existing is None:
            return None
        have = {"scenario": existing.scenario, "pair": existing.pair, "node": existing.node,
                "seed": existing.seed, "api": existing.firmware.api_version,
                "serial": existing.serial, "name": existing.name,
                "headings": existing.headings_deg}
        want = {"scenario": params.get("scenario"), "pair": pair if "pair" in params else None,
                "node": node if "node" in params else None,
                "seed": seed if "seed" in params else None,
                "api": api if "api" in params else None, "serial": serial, "name": name,
                "headings": headings}
        conflicts = {key: (v, have[key]) for key, v in want.items()
                     if v is not None and v != have[key]}
        if conflicts:
            detail = ", ".join(f"{key}={v!r} (it has {old!r})"
                               for key, (v, old) in conflicts.items())
            raise ConfigError(f"sim: args {params} address the existing simulated node "
                              f"{existing.name!r} (serial {existing.serial}) but ask for "
                              f"{detail}; give another serial= and name= for another unit",
                              key="args", value=params)
        return existing


def node_from_args(params: dict[str, str]) -> SimNode:
    """Create or reuse the node described by ``sim:`` args (already split into a dict).

    An existing node is reused only when every parameter the args give matches it;
    otherwise :class:`ConfigError` names the differences (never a silently different node).
    """
    unknown = set(params) - set(SIM_ARG_KEYS)
    if unknown:
        raise ConfigError(f"unknown sim: argument(s) {sorted(unknown)}; known: "
                          f"{list(SIM_ARG_KEYS)}", key="args", value=sorted(unknown))
    try:
        pair = int(params.get("pair", 0))
        node = int(params.get("node", 1))
        seed = int(params.get("seed", 0))
        api = int(params["api"], 0) if "api" in params else p.API_VERSION
    except ValueError as exc:
        raise ConfigError(f"sim: pair, node, seed and api must be integers, got {params}",
                          key="args", value=params) from exc
    realtime = params.get("realtime", "1") not in ("0", "false", "off")
    headings = parse_headings(params["headings"]) if "headings" in params else None
    existing = _reused_node(params, pair, node, seed, api, headings)
    if existing is not None:
        return existing
    return create_node(scenario=params.get("scenario", DEFAULT_SCENARIO), pair=pair, node=node,
                       serial=params.get("serial"), name=params.get("name"), seed=seed,
                       api_version=api, realtime=realtime, headings_deg=headings)
