"""Hardware-in-the-loop options: the same tests on simulated devices (default) or real ones.

``pytest hil_tests --radio usb:serial=ABC123 --switch /dev/ttyUSB0`` runs the driver tests
against a real transceiver and switch; without the options they run against the simulated
node (channel simulator behind the pyusb backend, ``sp8tsim://`` switch). Tests that need
the simulator (fault injection, ground truth) use the ``sim_node`` fixture and skip on
hardware; tests marked ``hardware`` run only when ``--radio`` and ``--switch`` are given.
"""

from __future__ import annotations

import pytest

HIL_TIME_BOUND_S = 60  # per test, enforced with SIGALRM (a module may set TIME_BOUND_S)
# the simulated switch's transports (firmware_iface.sim.testbed.SimNode.switch_address)
SIM_SWITCH_TRANSPORTS = ("sp8tsim", "pty", "hid", "http", "telnet")


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("sectormap hardware")
    group.addoption("--radio", default=None, metavar="ARGS",
                    help="transceiver args string, e.g. usb:serial=ABC123 (default: simulated)")
    group.addoption("--switch", default=None, metavar="ADDRESS",
                    help="switch address: a serial path or pyserial URL (/dev/ttyUSB0, "
                         "socket://host:port), mcl-usb:serial=…, http://HOST or "
                         "telnet://HOST[:PORT] (docs/protocol.md section 2.1)")
    group.addoption("--sim-switch", default="all", choices=("all", *SIM_SWITCH_TRANSPORTS),
                    help="transport of the simulated node's switch (default all: every test "
                         "on the device pair runs over each transport)")


@pytest.fixture
def default_time_bound_s() -> int:
    """Bound of a hardware-in-the-loop test whose module sets no ``TIME_BOUND_S``."""
    return HIL_TIME_BOUND_S


def pytest_configure(config: pytest.Config) -> None:
    radio, switch = config.getoption("--radio"), config.getoption("--switch")
    if bool(radio) != bool(switch):  # half a device pair: a usage error, not a skip
        given, missing = ("--radio", "--switch") if radio else ("--switch", "--radio")
        raise pytest.UsageError(f"{given} needs {missing}: give both to run on hardware "
                                f"(e.g. --radio usb:serial=ABC123 --switch /dev/ttyUSB0)")


@pytest.fixture(scope="session")
def hardware(request) -> tuple[str, str] | None:
    """``(radio_args, switch_url)`` when real devices were given, else ``None``."""
    radio = request.config.getoption("--radio")
    switch = request.config.getoption("--switch")
    return (radio, switch) if radio else None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--radio") and config.getoption("--switch"):
        return
    skip = pytest.mark.skip(reason="needs real radios: --radio ARGS --switch URL")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def sim_node(hardware):
    """A fresh simulated node on paper-room (pair 0, node 1); skipped on hardware."""
    if hardware is not None:
        pytest.skip("needs the simulator (fault injection / ground truth)")
    from sectormap.firmware_iface.sim import testbed
    node = testbed.create_node(scenario="paper-room", pair=0, node=1, serial="HIL0001",
                               name="hil1", replace=True)
    yield node
    testbed.remove_node("hil1")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """A test on the device pair runs once per switch transport of the simulated node
    (``--sim-switch``; all by default), once on real devices."""
    if "switch_transport" not in metafunc.fixturenames:
        return
    cfg = metafunc.config
    if cfg.getoption("--radio"):
        transports: tuple[str, ...] = ("hardware",)
    else:
        chosen = cfg.getoption("--sim-switch")
        transports = SIM_SWITCH_TRANSPORTS if chosen == "all" else (chosen,)
    metafunc.parametrize("switch_transport", transports)


@pytest.fixture
def device_pair(hardware, request, switch_transport) -> tuple[str, str]:
    """``(radio_args, switch_address)`` of the devices under test: real ones, or the
    simulated node with its switch on ``switch_transport``."""
    if hardware is not None:
        return hardware
    node = request.getfixturevalue("sim_node")
    return node.radio_args, node.switch_address(switch_transport)
