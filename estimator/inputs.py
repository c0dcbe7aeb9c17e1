"""Checking and indexing the estimator's inputs: echoes per node and sector, node poses."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable

from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import validate_poses
from sectormap.estimator.types import MapQuality, NodePose
from sectormap.firmware_iface import base as k

# An RTT above this is outside any room this system maps (one-way range 1536 m, the
# unambiguous range of the default sounding): such a value is an input error.
MAX_PLAUSIBLE_RTT_S = k.DEFAULT_SEQUENCE_LENGTH / k.DEFAULT_SAMPLE_RATE_HZ
# A fitted RTT slightly below zero (within one tap at the default rate) is the residue
# of the TX->RX leakage around 0 delay, not an over-the-air echo: it is ignored (and
# counted). A more negative RTT is no echo either, but says the DSP (or its calibration)
# misplaced something: it is dropped and the estimate flagged DEGRADED, naming the value.
LEAKAGE_RESIDUE_RTT_S = 1.0 / k.DEFAULT_SAMPLE_RATE_HZ


def check_echo(echo: Echo, node_id: int, sector: int) -> None:
    """Raise :class:`EstimatorError` when an echo's RTT, σ or SNR is not a usable number."""
    rtt = echo.rtt_s
    if not (isinstance(rtt, int | float) and math.isfinite(rtt)):
        raise EstimatorError(f"node {node_id} sector {sector}: RTT is not finite ({rtt!r})")
    if rtt > MAX_PLAUSIBLE_RTT_S:
        raise EstimatorError(f"node {node_id} sector {sector}: RTT {rtt!r} s beyond the "
                             f"unambiguous range ({MAX_PLAUSIBLE_RTT_S} s)")
    sig = echo.sigma_s
    if not (isinstance(sig, int | float) and math.isfinite(sig) and sig >= 0.0):
        raise EstimatorError(f"node {node_id} sector {sector}: RTT sigma must be finite and "
                             f">= 0, got {sig!r}")
    if not math.isfinite(echo.snr_db):
        raise EstimatorError(f"node {node_id} sector {sector}: SNR is not finite "
                             f"({echo.snr_db!r})")


def index_echoes(sector_echoes: Iterable[SectorEchoes], poses: Iterable[NodePose]
                 ) -> tuple[dict[int, dict[int, SectorEchoes]], dict[int, NodePose], MapQuality,
                            list[str]]:
    """Validate one sweep per node and index it as ``{node_id: {sector: SectorEchoes}}``.

    Returns the index, the poses by node id, the quality flags the inputs already imply
    (missing sectors or nodes → DEGRADED / SINGLE_NODE) and human-readable notes.
    RTTs below zero are dropped (see :data:`LEAKAGE_RESIDUE_RTT_S`; beyond one tap the
    estimate is flagged DEGRADED). Raises :class:`EstimatorError` for bad values (NaN or
    infinite RTT, unknown sector,
    duplicate sector, echoes of a node without a pose, impossible poses, no echoes at all).
    """
    by_pose = validate_poses(list(poses))
    index: dict[int, dict[int, SectorEchoes]] = {}
    residue = 0
    negative: list[str] = []
    bad_capture: list[str] = []
    for se in sector_echoes:
        if not isinstance(se, SectorEchoes):
            raise EstimatorError(f"expected SectorEchoes, got {type(se).__name__}")
        if not (isinstance(se.sector, int) and 0 <= se.sector < k.N_SECTORS):
            raise EstimatorError(f"node {se.node_id}: sector must be 0..{k.N_SECTORS - 1}, "
                                 f"got {se.sector!r}")
        if se.node_id not in by_pose:
            raise EstimatorError(f"echoes from node {se.node_id}, which has no pose "
                                 f"(poses given for nodes {sorted(by_pose)})")
        node = index.setdefault(se.node_id, {})
        if se.flags & EchoFlags.BAD_CAPTURE:
            # the capture behind it was not good (gap, overflow, unverified sector, ...):
            # the sector counts as missing
            bad_capture.append(f"node {se.node_id} sector {se.sector}: bad capture, not used")
            continue
        if se.sector in node:
            raise EstimatorError(f"node {se.node_id} sector {se.sector} given twice in one "
                                 "estimate")
        for e in se.echoes:
            check_echo(e, se.node_id, se.sector)
        if any(e.rtt_s < 0.0 for e in se.echoes):
            residue += sum(1 for e in se.echoes if -LEAKAGE_RESIDUE_RTT_S <= e.rtt_s < 0.0)
            for e in se.echoes:
                if e.rtt_s < -LEAKAGE_RESIDUE_RTT_S:
                    negative.append(f"node {se.node_id} sector {se.sector}: negative RTT "
                                    f"{e.rtt_s!r} s dropped")
            se = dataclasses.replace(se, echoes=tuple(e for e in se.echoes if e.rtt_s >= 0.0))
        node[se.sector] = se
    if not index:
        raise EstimatorError("no echoes given: at least one node's sweep is needed")
    quality = MapQuality.NONE
    notes: list[str] = list(bad_capture)
    index = {n: s for n, s in index.items() if s}
    if not index:
        raise EstimatorError("no usable echoes: every sector given was missing or flagged "
                             "as a bad capture")
    for node_id, sectors in sorted(index.items()):
        missing = sorted(set(range(k.N_SECTORS)) - set(sectors))
        if missing:
            quality |= MapQuality.DEGRADED
            notes.append(f"node {node_id}: sectors {missing} missing")
    absent = sorted(set(by_pose) - set(index))
    if absent:
        quality |= MapQuality.DEGRADED
        notes.append(f"nodes {absent} sent no echoes")
    if len(index) == 1:
        quality |= MapQuality.SINGLE_NODE
    if residue:
        notes.append(f"{residue} leakage-residue echoes (RTT < 0) ignored")
    if negative:
        quality |= MapQuality.DEGRADED
        notes += negative
    return index, {n: by_pose[n] for n in index}, quality, notes


def strongest_echo(se: SectorEchoes) -> Echo | None:
    """The sector's strongest echo (the STRONGEST flag if set, else the largest |amplitude|)."""
    if not se.echoes:
        return None
    flagged = [e for e in se.echoes if e.flags & EchoFlags.STRONGEST]
    if flagged:
        return flagged[0]
    return max(se.echoes, key=lambda e: abs(e.amplitude))
