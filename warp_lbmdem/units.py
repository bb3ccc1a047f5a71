"""The one place where physical (SI) and lattice units meet.

Lattice units: Δx = Δt = 1, fluid density 1, c_s² = 1/3.  Choosing

* the grain diameter d and the cells per diameter n gives Δx = d / n;
* τ (or a lattice viscosity ν_lu = (τ − 1/2)/3) and the physical viscosity ν give
  Δt = ν_lu Δx² / ν.

Every derived number is a property or method here: Δx, Δt, lattice ν, the conversion
factors of velocity, acceleration, pressure, force and torque, and the Mach number of a
physical velocity.  ``τ ≤ 1/2`` or a predicted ``Ma ≥ 0.1`` raise
:class:`~warp_lbmdem.errors.StabilityError`; ``0.05 ≤ Ma < 0.1`` warns.

Scene inputs that are finite but extreme (a viscosity of 1e-300, a grain of 1e-290 m) are refused
before any lattice is sized from them: :func:`check_conversion` checks, in decades, that every
derived factor lies in :data:`CONVERSION_RANGE` and names the scene key that drives it out
(:class:`~warp_lbmdem.errors.SceneError`); :func:`check_lattice_drive` refuses a drive too weak for
the arithmetic's precision to resolve (a hydraulic gradient of 1e-300 would run, silently, at k = 0).
"""

import math
import warnings
from dataclasses import dataclass

from .errors import SceneError, StabilityError

__all__ = ["LatticeUnits", "G", "CS", "MA_WARN", "MA_MAX", "check_tau", "omega_minus_from_lambda", "check_conversion",
           "check_lattice_drive", "CONVERSION_RANGE", "MIN_LATTICE_DRIVE"]

G = 9.81  # standard gravity (m/s²): hydraulic gradients and heads are in units of ρ_f G
CS = 1.0 / math.sqrt(3.0)  # lattice speed of sound
MA_WARN = 0.05
MA_MAX = 0.1


def check_tau(tau):
    """Raise StabilityError unless τ > 1/2 (the lattice viscosity would be ≤ 0)."""
    if not (isinstance(tau, (int, float)) and math.isfinite(tau)) or tau <= 0.5:
        raise StabilityError(
            f"tau must be > 0.5 (lattice viscosity (tau - 1/2)/3 must be positive), got {tau!r}"
        )
    return float(tau)


def omega_minus_from_lambda(tau, magic_lambda):
    """TRT: ω− from the magic parameter Λ = (τ+ − 1/2)(τ− − 1/2)."""
    check_tau(tau)
    if magic_lambda <= 0:
        raise StabilityError(f"TRT magic parameter Lambda must be > 0, got {magic_lambda!r}")
    tau_minus = 0.5 + magic_lambda / (tau - 0.5)
    return 1.0 / tau_minus


#: every number the unit conversion derives (Δx, Δt and the velocity, pressure, force, torque and
#: acceleration factors, SI) must lie in this range: squares and products of it stay finite in float64
CONVERSION_RANGE = (1e-150, 1e150)

# log10 of each derived factor = Σ coefficient · log10(input) over (Δx, ν, ρ, ν_lattice), with
# Δt = ν_lattice Δx² / ν: the formula as text and the inputs that enter it
_FACTORS = {
    "the cell size Δx": ({"dx": 1}, "m"),
    "the time step Δt = (τ − ½)Δx²/(3ν)": ({"dx": 2, "nu": -1, "nul": 1}, "s"),
    "the velocity scale Δx/Δt": ({"dx": -1, "nu": 1, "nul": -1}, "m/s"),
    "the pressure scale ρΔx²/Δt²": ({"rho": 1, "dx": -2, "nu": 2, "nul": -2}, "Pa"),
    "the force scale ρΔx⁴/Δt²": ({"rho": 1, "nu": 2, "nul": -2}, "N"),
    "the torque scale ρΔx⁵/Δt²": ({"rho": 1, "dx": 1, "nu": 2, "nul": -2}, "N m"),
    "the lattice acceleration factor Δt²/Δx": ({"dx": 3, "nu": -2, "nul": 2}, "s²/m"),
}
# a typical value of each input (water, sand at ~10 cells per grain): the input farthest from it (in
# decades) is named first as the one that drives an out-of-range factor
_TYPICAL = {"dx": 1e-4, "nu": 1e-6, "rho": 1e3}


def check_conversion(dx, nu, tau, rho, length_key="the grain size", cells_per_diameter=None):
    """Raise SceneError unless every number the conversion derives from Δx, ν, τ and ρ is finite and
    within :data:`CONVERSION_RANGE` (computed in decades, so nothing overflows on the way).

    The message names the scene key that drives the factor out of range (``fluid.kinematic_viscosity_m2_s``,
    ``fluid.density_kg_m3``, or ``length_key`` with ``domain.cells_per_diameter`` for Δx) with the range
    of that key that keeps every factor in range, the others held."""
    lo, hi = (math.log10(b) for b in CONVERSION_RANGE)
    check_tau(tau)
    keys = {"dx": f"{length_key} / domain.cells_per_diameter" + (f" = {cells_per_diameter}" if cells_per_diameter
                                                               else ""),
            "nu": "fluid.kinematic_viscosity_m2_s", "rho": "fluid.density_kg_m3"}
    values = {"dx": dx, "nu": nu, "rho": rho, "nul": (tau - 0.5) / 3.0}
    for k in ("dx", "nu", "rho"):
        v = values[k]
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            what = "Δx" if k == "dx" else keys[k]
            raise SceneError(f"{keys[k]} gives {what} = {v!r}: it must be a positive finite number")
    logs = {k: math.log10(v) for k, v in values.items()}
    for name, (coef, unit) in _FACTORS.items():
        e = sum(c * logs[k] for k, c in coef.items())
        if lo <= e <= hi:
            continue
        drivers = sorted((k for k in coef if k in _TYPICAL),
                         key=lambda k: -abs(logs[k] - math.log10(_TYPICAL[k])))
        k = drivers[0]
        # the range of this input that keeps every factor in range, the other inputs held
        a, b = -math.inf, math.inf
        for c2, _ in _FACTORS.values():
            c = c2.get(k, 0)
            if not c:
                continue
            rest = sum(cc * logs[kk] for kk, cc in c2.items() if kk != k)
            x1, x2 = (lo - rest) / c, (hi - rest) / c
            a, b = max(a, min(x1, x2)), min(b, max(x1, x2))
        if k == "dx":
            what = f"{keys['dx']} gives Δx = {dx:.4g} m, which"  # (Δx out of range itself: said once)
            allowed = f"Δx in [{10**a:.3g}, {10**b:.3g}] m" if a <= b else "no Δx"
            if a <= b and cells_per_diameter:
                n = cells_per_diameter
                allowed += f", i.e. {length_key} in [{n * 10**a:.3g}, {n * 10**b:.3g}] m at {n} cells per diameter"
        else:
            what = f"{keys[k]} = {values[k]:.4g}"
            allowed = f"{keys[k]} in [{10**a:.3g}, {10**b:.3g}]" if a <= b else f"no {keys[k]}"
        others = [keys[kk] for kk in drivers[1:]]
        made = (f"{keys['dx']} gives Δx = {dx:.4g} m" if coef == {"dx": 1}
                else f"{what} makes {name} = 1e{e:+.0f} {unit}")
        raise SceneError(
            f"{made}, outside the range {CONVERSION_RANGE[0]:g} .. "
            f"{CONVERSION_RANGE[1]:g} that the unit conversion allows; allowed here: {allowed}"
            + (f" (with {', '.join(others)} as set)" if others else ""))


#: weakest lattice drive a precision resolves, (density difference between pressure faces, body force):
#: the face densities 1 ± Δρ/2 are compute-precision numbers (fp32: Δρ = 3e-6 gave k 4 % off, 3e-5
#: 0.4 %, 3e-4 0.004 % on a test bed); a body force adds to the stored deviations f − w (fp16 storage:
#: 7.5e-14 gave k 98 % off, 7.5e-10 0.4 %; fp32 stayed right to 7.5e-22; fp64's floor is its range)
MIN_LATTICE_DRIVE = {"fp16": (1e-4, 1e-8), "fp32": (1e-4, 1e-30), "fp64": (1e-11, 1e-280)}


def check_lattice_drive(value, precision, key, setting, body_force=False):
    """Raise SceneError when a lattice drive (``value``: the face density difference, or the body force
    with ``body_force=True``) is below what ``precision`` resolves (:data:`MIN_LATTICE_DRIVE`); ``key`` =
    ``setting`` is the scene value that sets it (the drive is proportional to it)."""
    floor = MIN_LATTICE_DRIVE[precision][1 if body_force else 0]
    value = abs(float(value))
    if value >= floor or not (setting > 0):
        return
    what = "body force" if body_force else "density difference between the pressure faces"
    need = setting * floor / value if value > 0 else math.inf
    allowed = f"{key} ≥ {need:.3g}" if math.isfinite(need) else f"a larger {key}"
    raise SceneError(
        f"{key} = {setting:g} drives the lattice with a {what} of {value:.3g}, below the {floor:g} that "
        f"fluid.precision = {precision!r} resolves (the flow would be lost in rounding); allowed here: {allowed} "
        f"(Darcy flow: k does not depend on the gradient)" + ("" if precision == "fp64" else
                                                            ", or fluid.precision = 'fp64'"))


@dataclass(frozen=True)
class LatticeUnits:
    """Conversion between SI and lattice units.

    dx : cell size (m); dt : time step (s); tau : BGK/TRT relaxation time of the
    symmetric part; rho : physical fluid density (kg/m³), lattice density 1;
    nu : physical kinematic viscosity (m²/s).
    """

    dx: float
    dt: float
    tau: float
    rho: float = 1000.0
    nu: float = 1.0e-6

    def __post_init__(self):
        check_tau(self.tau)
        for name in ("dx", "dt", "rho", "nu"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise StabilityError(f"{name} must be a positive finite number, got {v!r}")

    # --- construction -----------------------------------------------------------------
    @classmethod
    def from_grain(cls, diameter_m, cells_per_diameter, nu=1.0e-6, tau=None, nu_lattice=None, rho=1000.0):
        """Δx from the grain diameter and cells per diameter; Δt from τ (or a lattice ν)."""
        if not (diameter_m > 0):
            raise StabilityError(f"grain diameter must be > 0 m, got {diameter_m!r}")
        if not (cells_per_diameter > 0):
            raise StabilityError(f"cells_per_diameter must be > 0, got {cells_per_diameter!r}")
        return cls.from_dx(diameter_m / cells_per_diameter, nu=nu, tau=tau, nu_lattice=nu_lattice, rho=rho)

    @classmethod
    def from_dx(cls, dx, nu=1.0e-6, tau=None, nu_lattice=None, rho=1000.0):
        if (tau is None) == (nu_lattice is None):
            raise ValueError("give exactly one of tau or nu_lattice")
        if tau is None:
            if not nu_lattice > 0:
                raise StabilityError(f"lattice viscosity must be > 0, got {nu_lattice!r}")
            tau = 0.5 + 3.0 * nu_lattice
        check_tau(tau)
        nu_lu = (tau - 0.5) / 3.0
        dt = nu_lu * dx * dx / nu
        return cls(dx=float(dx), dt=float(dt), tau=float(tau), rho=float(rho), nu=float(nu))

    # --- derived numbers ----------------------------------------------------------------
    @property
    def nu_lattice(self):
        """Lattice kinematic viscosity (τ − 1/2)/3."""
        return (self.tau - 0.5) / 3.0

    @property
    def velocity_scale(self):
        """m/s per lattice velocity unit (Δx/Δt)."""
        return self.dx / self.dt

    @property
    def pressure_scale(self):
        """Pa per lattice pressure unit (ρ Δx²/Δt²)."""
        return self.rho * self.dx**2 / self.dt**2

    @property
    def force_scale(self):
        """N per lattice force unit (ρ Δx⁴/Δt²)."""
        return self.rho * self.dx**4 / self.dt**2

    @property
    def torque_scale(self):
        """N·m per lattice torque unit (ρ Δx⁵/Δt²)."""
        return self.rho * self.dx**5 / self.dt**2

    def velocity_to_lattice(self, u):
        return u * self.dt / self.dx

    def velocity_to_physical(self, u_lu):
        return u_lu * self.dx / self.dt

    def length_to_lattice(self, x):
        return x / self.dx

    def length_to_physical(self, x_lu):
        return x_lu * self.dx

    def time_to_steps(self, t):
        return t / self.dt

    def acceleration_to_lattice(self, a):
        """Body-force acceleration (m/s²) to lattice units (Δt²/Δx)."""
        return a * self.dt**2 / self.dx

    def pressure_to_physical(self, p_lu):
        return p_lu * self.pressure_scale

    def pressure_to_lattice(self, p):
        return p / self.pressure_scale

    def density_difference_for_pressure(self, dp):
        """Lattice density difference Δρ that gives the physical pressure difference dp (Pa)."""
        return self.pressure_to_lattice(dp) * 3.0

    def density_difference_for_gradient(self, gradient, cells):
        """Lattice density difference Δρ across ``cells`` cells along the flow for a hydraulic gradient
        i = ΔP / (ρ g L)."""
        return self.density_difference_for_pressure(gradient * self.rho * G * cells * self.dx)

    def force_to_physical(self, f_lu):
        return f_lu * self.force_scale

    def torque_to_physical(self, t_lu):
        return t_lu * self.torque_scale

    def mach(self, u):
        """Mach number of a physical speed u (m/s)."""
        return abs(self.velocity_to_lattice(u)) / CS

    def check_mach(self, u, what="velocity"):
        """Raise at Ma ≥ 0.1, warn at Ma ≥ 0.05; returns Ma."""
        ma = self.mach(u)
        if not math.isfinite(ma) or ma >= MA_MAX:
            # at a fixed Δx the lattice velocity u Δt/Δx grows with τ − ½ (Δt = (τ − ½) Δx² / 3ν)
            tau_ok = 0.5 + (self.tau - 0.5) * 0.95 * MA_MAX / ma if math.isfinite(ma) and ma > 0 else float("nan")
            raise StabilityError(
                f"predicted Mach number of the {what} ({u:.4g} m/s) is {ma:.3g}, must be < {MA_MAX}"
                f" (lattice velocity {self.velocity_to_lattice(u):.3g}): lower fluid.tau to at most {tau_ok:.4g} "
                f"(the lattice velocity grows with τ − ½ at a fixed Δx) or raise domain.cells_per_diameter"
            )
        if ma >= MA_WARN:
            warnings.warn(
                f"Mach number of the {what} is {ma:.3g} (>= {MA_WARN}): compressibility error grows as Ma²",
                stacklevel=2,
            )
        return ma

    def as_dict(self):
        return {
            "dx_m": self.dx,
            "dt_s": self.dt,
            "tau": self.tau,
            "nu_lattice": self.nu_lattice,
            "rho_kg_m3": self.rho,
            "nu_m2_s": self.nu,
            "velocity_scale_m_s": self.velocity_scale,
            "pressure_scale_pa": self.pressure_scale,
            "force_scale_n": self.force_scale,
        }
