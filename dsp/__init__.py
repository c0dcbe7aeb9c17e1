"""Digital signal processing: sounding sequences, captures → CIRs, calibration, echoes.

Typical use (one sweep of one node)::

    from sectormap.dsp import SequenceSpec, load_calibration, process_sweep
    cir, echoes = process_sweep(captures, SequenceSpec("zc", 1024, 1), load_calibration(p))

Units and shapes are documented on every function; see ``docs/dsp.md``.
"""

from sectormap.dsp.calibration import (
    CALIBRATION_SCHEMA,
    CALIBRATION_VERSION,
    Calibration,
    LeakageTemplate,
    load_calibration,
    measure_calibration,
)
from sectormap.dsp.correlate import (
    TAPERS,
    Correlator,
    average_periods,
    check_capture,
    cir_from_periods,
    cir_per_period,
    combine_complementary,
    correlate_captures,
    make_correlator,
    noise_power_from_tail,
    spectral_taper,
)
from sectormap.dsp.detect import (
    DetectorConfig,
    detect_echoes,
    os_cfar_alpha,
    os_cfar_threshold,
    paper_rule,
)
from sectormap.dsp.fit import (
    crb_delay,
    crb_delay_samples,
    newton_fit,
    phase_ramp,
    rms_bandwidth,
)
from sectormap.dsp.leakage import LeakageModel, leak_fit_weight
from sectormap.dsp.pipeline import CalibratedSweep, calibrated_cirs, process_sweep
from sectormap.dsp.sequences import SEQUENCE_KINDS, SequenceSpec, golay_pair, mls, zadoff_chu
from sectormap.dsp.types import CIR, Echo, EchoFlags, SectorEchoes

__all__ = [
    "CALIBRATION_SCHEMA", "CALIBRATION_VERSION", "CIR", "CalibratedSweep", "Calibration",
    "Correlator", "DetectorConfig", "Echo", "EchoFlags", "LeakageModel", "LeakageTemplate",
    "SEQUENCE_KINDS", "SectorEchoes", "SequenceSpec", "TAPERS", "average_periods",
    "calibrated_cirs", "check_capture", "cir_from_periods", "cir_per_period",
    "combine_complementary", "correlate_captures", "crb_delay", "crb_delay_samples",
    "detect_echoes", "golay_pair", "leak_fit_weight", "load_calibration", "make_correlator",
    "measure_calibration", "mls",
    "newton_fit", "noise_power_from_tail", "os_cfar_alpha", "os_cfar_threshold", "paper_rule",
    "phase_ramp", "process_sweep", "rms_bandwidth", "spectral_taper", "zadoff_chu",
]
