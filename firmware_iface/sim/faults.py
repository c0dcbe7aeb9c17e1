"""Scriptable fault injection for the simulated transceiver and switch.

A :class:`FaultPlan` is a list of :class:`Fault` rules shared by the simulated devices of a
node. Each device asks the plan at its fault sites (every vendor control request, every
bulk frame, every capture trigger, every switch command) whether a fault fires there.
A rule fires after ``after`` matching events have passed and then ``times`` times in a
row; ``fired`` counts how often it did, so a test can check that the fault really
happened.

Example::

    plan = FaultPlan()
    plan.add("crc_error", after=3)                      # corrupt the 4th bulk frame
    plan.add("stall", request="CAPTURE_ARM", errno=16)  # EBUSY on the next arm
    plan.add("unplug", request="CAPTURE_TRIGGER", after=2, replug_after_s=0.05)
    plan.add("switch_wrong_state", command="set", after=1, times=2)
    plan.add("switch_late_reply", command="query", delay_s=0.3)  # after the host's timeout
    plan.add("switch_unplug", command="set", replug_after_s=0.2)  # the switch vanishes
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from sectormap.firmware_iface.base import ConfigError

# kind -> site where the device asks for it
FAULT_SITES = {
    "control_timeout": "control",  # the request never completes; the host's timeout expires
    "stall": "control",  # EP0 stall with errno (param errno, default EIO)
    "unplug": "control",  # device vanishes (param replug_after_s, None = stays away)
    "bulk_timeout": "bulk",  # a bulk read gets nothing before its timeout
    "short_read": "bulk",  # the frame is cut short (param keep_fraction, default 0.5)
    "crc_error": "bulk",  # one payload byte flipped after the CRC was computed
    "sequence_gap": "bulk",  # the frame is lost on the device (its sequence number skipped)
    "bulk_unplug": "bulk",  # device vanishes during a bulk read (param replug_after_s)
    "overflow": "trigger",  # the capture's FIFO overflows: frames carry OVERFLOW
    "switch_no_reply": "switch",  # the switch swallows a command
    "switch_garbage": "switch",  # the switch answers with noise bytes instead
    "switch_wrong_state": "switch",  # acknowledges a set but lands on another port
    "switch_late_reply": "switch",  # answers delay_s late (param delay_s, default 0.5)
    "switch_unplug": "switch",  # port/connection vanishes with the command (replug_after_s)
}


@dataclass
class Fault:
    """One scripted fault.

    ``request`` filters control faults by request name (e.g. ``"CAPTURE_TRIGGER"``);
    ``command`` filters switch faults by ``"set"``, ``"query"`` or ``"info"``;
    ``params`` holds kind-specific values (``errno``, ``replug_after_s``, ``keep_fraction``,
    ``port``, ``garbage``, ``delay_s``).
    """

    kind: str
    after: int = 0
    times: int = 1
    request: str | None = None
    command: str | None = None
    params: dict[str, object] = field(default_factory=dict)
    seen: int = 0
    fired: int = 0

    @property
    def site(self) -> str:
        return FAULT_SITES[self.kind]

    @property
    def exhausted(self) -> bool:
        return self.fired >= self.times


def replug_after(delay_s: float | None, replug: Callable[[], None]) -> None:
    """Bring an unplugged device back: call ``replug`` on a daemon timer ``delay_s`` seconds
    from now (an unplug fault's ``replug_after_s``); ``None`` leaves it unplugged."""
    if delay_s is not None:
        timer = threading.Timer(delay_s, replug)
        timer.daemon = True
        timer.start()


class FaultPlan:
    """Thread-safe set of fault rules consulted by the simulated devices."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._faults: list[Fault] = []

    def add(self, kind: str, *, after: int = 0, times: int = 1, request: str | None = None,
            command: str | None = None, **params: object) -> Fault:
        """Add a rule and return it (its ``fired`` counter tells whether it fired)."""
        if kind not in FAULT_SITES:
            raise ConfigError(f"unknown fault kind {kind!r}; known: {sorted(FAULT_SITES)}",
                              key="kind", value=kind)
        if after < 0 or times < 1:
            raise ConfigError(f"fault {kind}: after must be >= 0 and times >= 1, got "
                              f"after={after}, times={times}", key="after", value=(after, times))
        if command not in (None, "set", "query", "info"):
            raise ConfigError(f"fault {kind}: command must be set, query or info, got "
                              f"{command!r}", key="command", value=command)
        if kind == "switch_wrong_state" and command is None:
            command = "set"  # only a set can land on the wrong port
        fault = Fault(kind, after, times, request, command, dict(params))
        with self._lock:
            self._faults.append(fault)
        return fault

    def clear(self) -> None:
        with self._lock:
            self._faults.clear()

    @property
    def faults(self) -> list[Fault]:
        with self._lock:
            return list(self._faults)

    def check(self, site: str, *, request: str | None = None,
              command: str | None = None) -> Fault | None:
        """Count one event at ``site`` and return the fault that fires on it, if any.

        Every matching rule counts the event; the first rule due fires.
        """
        fired: Fault | None = None
        with self._lock:
            for fault in self._faults:
                if fault.site != site or fault.exhausted:
                    continue
                if fault.request is not None and fault.request != request:
                    continue
                if fault.command is not None and fault.command != command:
                    continue
                fault.seen += 1
                if fired is None and fault.seen > fault.after:
                    fault.fired += 1
                    fired = fault
        return fired
