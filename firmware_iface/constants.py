"""Physical constants and the radio defaults of the system: the one home of every number.

Units are in the names. Every other module imports from here instead of writing a
literal, so a changed default changes everywhere at once.
"""

from __future__ import annotations

# --- physics -----------------------------------------------------------------------------
SPEED_OF_LIGHT_M_S = 299_792_458.0
BOLTZMANN_J_PER_K = 1.380_649e-23
REFERENCE_TEMPERATURE_K = 290.0  # IEEE standard noise temperature for kTB
VACUUM_PERMITTIVITY_F_PER_M = 8.854_187_8128e-12

# --- radio defaults (docs/protocol.md, ../README.md) --------------------------------------
DEFAULT_CARRIER_HZ = 3.5e9
DEFAULT_SAMPLE_RATE_HZ = 100e6
DEFAULT_BANDWIDTH_HZ = 100e6
DEFAULT_TX_POWER_DBM = 10.0
DEFAULT_RX_GAIN_DB = 10.0
DEFAULT_NOISE_FIGURE_DB = 7.0
DEFAULT_LEAKAGE_ISOLATION_DB = 35.0  # TX port to RX port, full-duplex self-interference
DEFAULT_LEAKAGE_DELAY_S = 0.3e-9  # coupling path length, a few centimetres
DEFAULT_SYSTEM_DELAY_S = 47.3e-9  # fixed pipeline delay of the simulated radio
ADC_FULL_SCALE_DBM = 0.0  # power at the ADC input (after RX gain) of a full-scale complex tone
ADC_FULL_SCALE_CODE = 32767  # int16 full scale

# --- sounding defaults -------------------------------------------------------------------
DEFAULT_SEQUENCE_LENGTH = 1024
DEFAULT_ZC_ROOT = 1
DEFAULT_PERIODS = 64  # coherently averaged periods a sector dwell
DEFAULT_DISCARD_PERIODS = 1  # periods dropped after a sector switch
# echoes are searched up to this one-way range: every path of a 50 m hall to third order
# and its pulse tail; the rest of the CIR (to 768 m at N = 1024) only holds noise
DEFAULT_MAX_ECHO_RANGE_M = 150.0

# --- antenna and geometry ----------------------------------------------------------------
N_SECTORS = 8
SECTOR_SPACING_DEG = 360.0 / N_SECTORS
DEFAULT_SECTOR_BEAMWIDTH_DEG = 45.0  # azimuth half-power beamwidth
DEFAULT_SIDELOBE_DB = -20.0  # side/back-lobe floor relative to boresight
DEFAULT_SECTOR_PEAK_GAIN_DBI = 10.0
DEFAULT_ELEVATION_BEAMWIDTH_DEG = 60.0
DEFAULT_NODE_HEIGHT_M = 1.5
WALL_SECTORS = (0, 2, 4, 6)  # face walls under the paper's orientation assumption
CORNER_SECTORS = (1, 3, 5, 7)
