"""Building materials and their Fresnel reflection coefficients at the carrier.

Permittivity and conductivity come from ITU-R P.2040-1 Table 3 (``materials.toml``).
Reflection uses the Fresnel equations for a half-space, or the slab formula of P.2040
§2.2.3 when the material has a thickness. Polarisation: the antennas are vertically
polarised, so a vertical surface (a wall, a furniture side) is hit in TE (E perpendicular
to the plane of incidence) and a horizontal one (floor, ceiling, table top) in TM.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cache
from importlib import resources

import numpy as np

from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S, VACUUM_PERMITTIVITY_F_PER_M
from sectormap.firmware_iface.sim.errors import SceneError

MATERIALS_SCHEMA = "sectormap.materials/1"


@dataclass(frozen=True)
class Material:
    """One material: ITU-R P.2040 fit ``eta' = a f^b``, ``sigma = c f^d`` (f in GHz)."""

    name: str
    a: float
    b: float
    c: float
    d: float
    range_ghz: tuple[float, float]
    thickness_m: float | None = None
    penetration_loss_db: float = math.inf

    def relative_permittivity(self, frequency_hz: float) -> complex:
        """Complex relative permittivity ``eta' - j sigma / (2 pi f eps0)`` at ``frequency_hz``."""
        f_ghz = frequency_hz / 1e9
        eps_real = self.a * f_ghz**self.b
        sigma = self.c * f_ghz**self.d
        return complex(eps_real, -sigma / (2 * math.pi * frequency_hz * VACUUM_PERMITTIVITY_F_PER_M))

    def reflection(self, cos_incidence: np.ndarray, frequency_hz: float, *,
                   vertical_surface: bool) -> np.ndarray:
        """Complex reflection coefficient for incidence cosines ``cos_incidence`` (any shape).

        ``cos_incidence`` = cos of the angle to the surface normal, in [0, 1].
        TE for vertical surfaces, TM for horizontal ones (vertically polarised antennas).
        """
        eta = self.relative_permittivity(frequency_hz)
        cos_t = np.clip(np.asarray(cos_incidence, dtype=float), 0.0, 1.0)
        sin2 = 1.0 - cos_t**2
        root = np.sqrt(eta - sin2 + 0j)
        if vertical_surface:  # TE
            r = (cos_t - root) / (cos_t + root)
        else:  # TM
            r = (eta * cos_t - root) / (eta * cos_t + root)
        if self.thickness_m is None:
            return r
        wavelength = SPEED_OF_LIGHT_M_S / frequency_hz
        q = 2 * math.pi * self.thickness_m / wavelength * root
        phase = np.exp(-2j * q)
        return r * (1 - phase) / (1 - r**2 * phase)


def _parse_material(name: str, entry: dict, source: str) -> Material:
    try:
        a, b, c, d = (float(entry[key]) for key in ("a", "b", "c", "d"))
        lo, hi = (float(x) for x in entry.get("range_ghz", (0.0, math.inf)))
        thickness = entry.get("thickness_m")
        loss = entry.get("penetration_loss_db", "inf")
        loss = math.inf if loss == "inf" else float(loss)
    except (KeyError, TypeError, ValueError) as exc:
        raise SceneError(f"{source}: material {name!r} is malformed ({exc!r}); it needs numbers "
                         "a, b, c, d", key=f"materials.{name}", value=entry) from exc
    if thickness is not None and not (isinstance(thickness, int | float) and thickness > 0):
        raise SceneError(f"{source}: materials.{name}.thickness_m must be > 0, got {thickness!r}",
                         key=f"materials.{name}.thickness_m", value=thickness)
    return Material(name, a, b, c, d, (lo, hi), float(thickness) if thickness else None, loss)


@cache
def builtin_materials() -> dict[str, Material]:
    """The shipped material table, keyed by name."""
    text = resources.files(__package__).joinpath("materials.toml").read_text()
    data = tomllib.loads(text)
    return {name: _parse_material(name, entry, "materials.toml")
            for name, entry in data["materials"].items()}


def material_table(extra: dict | None = None, source: str = "scene") -> dict[str, Material]:
    """The built-in table plus a scene's own ``[materials.*]`` entries (which may override)."""
    table = dict(builtin_materials())
    for name, entry in (extra or {}).items():
        if not isinstance(entry, dict):
            raise SceneError(f"{source}: materials.{name} must be a table", key=f"materials.{name}",
                             value=entry)
        table[name] = _parse_material(name, entry, source)
    return table
