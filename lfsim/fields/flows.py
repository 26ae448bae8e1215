"""Known 3-D flows: analytic, steady velocity fields for PIV pairs with a known truth.

Positions in mm (object space, docs/conventions.md: x, y lateral, z depth from the focal plane,
the volume centred on the origin), velocities in mm/s. Every flow is a frozen dataclass of named
parameters with documented defaults, registered by name at the bottom of this module, and has

* ``velocity(points_mm) -> (N, 3)`` mm/s, vectorised over ``points_mm`` of shape (N, 3);
* ``solid(points_mm) -> (N,)`` bool: points inside a body (the cylinder), where no tracer can
  be; the velocity there is 0;
* ``divergence_free``: whether ∇·u = 0 (every flow here; tested by central differences).

A flow is written as a spec, ``NAME:key=value,...`` (``--flow lamb-oseen:gamma_mm2_s=800``), or as
a TOML table ``[flow]`` with ``name = "lamb-oseen"`` and the parameters as keys. Unknown flows,
unknown parameters and non-finite values are :class:`lfsim.common.settings.ConfigError` naming the
flow and the parameter. :func:`flow_to_text` gives the canonical spec (every parameter, floats in
round-trip form): that is what a run records.

The formulas are in each class's docstring and in docs/flows.md. :func:`advect` moves points
along a flow with an adaptive Dormand–Prince 5(4) Runge–Kutta scheme to a stated error bound.

This module imports numpy, scipy.special and the standard library only.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from lfsim.common.settings import ConfigError, build, load_toml, positive

__all__ = [
    "Axis",
    "Flow",
    "FLOWS",
    "Uniform",
    "SolidBodyRotation",
    "LambOseen",
    "Burgers",
    "HillVortex",
    "ABC",
    "CylinderWake",
    "parse_flow",
    "flow_from_table",
    "load_flow",
    "flow_to_text",
    "flow_names",
    "max_speed",
    "AdvectionError",
    "advect",
    "DORMAND_PRINCE",
]

Axis = Literal["x", "y", "z"]
_AXIS = {name: k for k, name in enumerate(typing.get_args(Axis))}  # x: 0, y: 1, z: 2


def _frame(axis: str) -> tuple[int, int, int]:
    """(a, p, q): the axis index and the two others in right-handed order (e_p x e_q = e_a)."""
    a = _AXIS[axis]
    return a, (a + 1) % 3, (a + 2) % 3


def _points(points_mm: Any) -> np.ndarray:
    p = np.asarray(points_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points_mm must have shape (N, 3) (got {p.shape})")
    return p


class Flow:
    """Base of the registered flows (each a frozen dataclass of its parameters)."""

    #: the registered name (``--flow NAME:...``)
    name: ClassVar[str] = ""
    #: whether ∇·u = 0 away from solid bodies (tested numerically)
    divergence_free: ClassVar[bool] = True

    def velocity(self, points_mm: Any) -> np.ndarray:  # pragma: no cover - overridden
        """(N, 3) velocity in mm/s at ``points_mm`` (N, 3) in mm."""
        raise NotImplementedError

    def solid(self, points_mm: Any) -> np.ndarray:
        """(N,) bool: the points inside a solid body (none by default)."""
        return np.zeros(len(_points(points_mm)), dtype=bool)

    def validate(self, source: str) -> None:
        """Rules across parameters (called by :func:`lfsim.common.settings.build`)."""

    def to_text(self) -> str:
        return flow_to_text(self)


class _AboutAxis(Flow):
    """Base of the flows about an axis through a centre c: the subclass declares ``axis`` and
    ``x0_mm``, ``y0_mm``, ``z0_mm`` (c) and gives :meth:`_about`, the velocity from the offsets
    from c in the frame of the axis (or, like the cylinder, its own :meth:`velocity`)."""

    def velocity(self, points_mm: Any) -> np.ndarray:
        r = _points(points_mm) - self._centre()
        return self._about(r, *_frame(self.axis))

    def _centre(self) -> np.ndarray:
        return np.array([self.x0_mm, self.y0_mm, self.z0_mm])

    def _about(self, r: np.ndarray, a: int, i: int, j: int) -> np.ndarray:  # pragma: no cover
        """(N, 3) velocity at the offsets ``r`` = x − c; ``a`` the axis, (i, j) the plane across
        it, right-handed (:func:`_frame`)."""
        raise NotImplementedError


def _swirl(r: np.ndarray, i: int, j: int, omega: Any) -> np.ndarray:
    """The velocity ω e_a × r of an angular velocity ω (one, or one per point) about the axis a:
    u_i = −ω r_j, u_j = ω r_i, 0 along the axis."""
    out = np.zeros_like(r)
    out[:, i] = -omega * r[:, j]
    out[:, j] = omega * r[:, i]
    return out


# --------------------------------------------------------------------------------------------
# the flows


@dataclass(frozen=True)
class Uniform(Flow):
    """Uniform motion: u = (u, v, w), the same everywhere. Trajectory x(t) = x0 + u t."""

    name: ClassVar[str] = "uniform"
    u_mm_s: float = 50.0  # 50 mm/s: 1 voxel (0.1 mm) in dt = 2 ms
    v_mm_s: float = 0.0
    w_mm_s: float = 0.0

    def velocity(self, points_mm: Any) -> np.ndarray:
        p = _points(points_mm)
        return np.broadcast_to(np.array([self.u_mm_s, self.v_mm_s, self.w_mm_s]), p.shape).copy()


@dataclass(frozen=True)
class SolidBodyRotation(_AboutAxis):
    """Solid-body rotation about an axis through the centre c: u = Ω e_axis × (x − c).

    In the plane across the axis (p, q right-handed with the axis: (y, z) for x, (z, x) for y,
    (x, y) for z): u_p = −Ω (q − c_q), u_q = Ω (p − c_p), u_axis = 0. Trajectory: a rotation by
    the angle Ω t about the axis (counter-clockwise seen from +axis for Ω > 0).
    """

    name: ClassVar[str] = "rotation"
    omega_rad_s: float = 10.0  # 10 rad/s: 70 mm/s at 7 mm from the axis
    axis: Axis = "z"
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    z0_mm: float = 0.0

    def _about(self, r: np.ndarray, a: int, i: int, j: int) -> np.ndarray:
        return _swirl(r, i, j, self.omega_rad_s)


def _swirl_over_r(r2: np.ndarray, gamma: float, rc: float) -> np.ndarray:
    """u_θ / r of a Lamb–Oseen profile, u_θ = Γ / (2π r) (1 − exp(−r²/r_c²)), stable at r = 0
    (where it tends to Γ / (2π r_c²))."""
    x = r2 / rc**2
    small = x < 1e-8
    f = np.where(small, 1.0 - 0.5 * x, -np.expm1(-x) / np.where(small, 1.0, x))
    return gamma / (2.0 * math.pi * rc**2) * f


def _lamb_oseen(r: np.ndarray, i: int, j: int, gamma: float, rc: float) -> np.ndarray:
    """The Lamb–Oseen swirl at the offsets ``r`` from the axis (plane (i, j) across it)."""
    return _swirl(r, i, j, _swirl_over_r(r[:, i] ** 2 + r[:, j] ** 2, gamma, rc))


@dataclass(frozen=True)
class LambOseen(_AboutAxis):
    """Lamb–Oseen vortex about an axis through c: azimuthal velocity only,

        u_θ(r) = Γ / (2π r) · (1 − exp(−r² / r_c²)),

    r the distance from the axis, Γ the circulation (> 0: counter-clockwise seen from +axis),
    r_c the core radius (r_c² = 4 ν t of the diffusing line vortex). u_θ peaks at r = 1.1209 r_c
    with 0.6382 Γ / (2π r_c); solid-body rotation Γ / (2π r_c²) near the axis, a potential vortex
    far from it.
    """

    name: ClassVar[str] = "lamb-oseen"
    gamma_mm2_s: float = 500.0  # peak u_θ = 51 mm/s with r_c = 1 mm
    rc_mm: float = positive(default=1.0)
    axis: Axis = "z"
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    z0_mm: float = 0.0

    def _about(self, r: np.ndarray, a: int, i: int, j: int) -> np.ndarray:
        return _lamb_oseen(r, i, j, self.gamma_mm2_s, self.rc_mm)


@dataclass(frozen=True)
class Burgers(_AboutAxis):
    """Burgers vortex about an axis through c: the Lamb–Oseen swirl held steady by an
    axisymmetric strain,

        u_r = −(α/2) r,   u_axis = α (a − c_a),   u_θ = Γ / (2π r) · (1 − exp(−r² / r_c²)),

    α the axial strain rate (> 0: stretching), r_c² = 4 ν / α (so ν = α r_c² / 4 is the viscosity
    that keeps the core steady). ∇·u = −α + α = 0.
    """

    name: ClassVar[str] = "burgers"
    gamma_mm2_s: float = 500.0
    rc_mm: float = positive(default=1.0)
    alpha_1_s: float = positive(default=10.0)  # 10 1/s: 35 mm/s axially at 3.55 mm (paper depth)
    axis: Axis = "z"
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    z0_mm: float = 0.0

    def _about(self, r: np.ndarray, a: int, i: int, j: int) -> np.ndarray:
        out = _lamb_oseen(r, i, j, self.gamma_mm2_s, self.rc_mm)  # then the strain:
        half = 0.5 * self.alpha_1_s
        out[:, i] -= half * r[:, i]
        out[:, j] -= half * r[:, j]
        out[:, a] = self.alpha_1_s * r[:, a]
        return out


@dataclass(frozen=True)
class HillVortex(_AboutAxis):
    """Hill's spherical vortex of radius a, steady in the frame that moves with it: the stream
    at infinity is U along +axis (in fluid at rest the vortex travels at U along −axis).

    With z the coordinate along the axis and r the distance from it (both from the centre c),
    R² = r² + z², Stokes' stream function (Lamb, Hydrodynamics §165), signs for a stream +U:

        inside  (R < a):  u_z = −(3U/2) (1 − (2r² + z²)/a²),   u_r = −(3U/2) r z / a²
        outside (R ≥ a):  u_z = U (1 − a³/R³) + (3U/2) a³ r² / R⁵,   u_r = −(3U/2) a³ r z / R⁵

    u = −(3/2) U e_axis at the centre, 0 at the stagnation points (0, 0, ±a), +(3/2) U on the
    equator (r = a, z = 0); the sphere is a stream surface. The velocity is continuous at R = a,
    its gradient is not: the azimuthal vorticity, 15 U r / (2 a²) in magnitude inside, is 0
    outside (the flow is irrotational there).
    """

    name: ClassVar[str] = "hill"
    u_mm_s: float = 50.0
    a_mm: float = positive(default=3.0)
    axis: Axis = "z"
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    z0_mm: float = 0.0

    def _about(self, d: np.ndarray, ia: int, i: int, j: int) -> np.ndarray:
        z = d[:, ia]
        r2 = d[:, i] ** 2 + d[:, j] ** 2
        R2 = r2 + z**2
        U, a = self.u_mm_s, self.a_mm
        inside = R2 < a * a
        with np.errstate(divide="ignore", invalid="ignore"):
            R5 = np.where(inside, 1.0, R2) ** 2.5
            R3 = np.where(inside, 1.0, R2) ** 1.5
            uz_out = U * (1.0 - a**3 / R3) + 1.5 * U * a**3 * r2 / R5
            ur_over_r_out = -1.5 * U * a**3 * z / R5
        uz_in = -1.5 * U * (1.0 - (2.0 * r2 + z**2) / a**2)
        ur_over_r_in = -1.5 * U * z / a**2
        uz = np.where(inside, uz_in, uz_out)
        w = np.where(inside, ur_over_r_in, ur_over_r_out)
        out = np.empty_like(d)
        out[:, ia] = uz
        out[:, i] = w * d[:, i]
        out[:, j] = w * d[:, j]
        return out


@dataclass(frozen=True)
class ABC(Flow):
    """Arnold–Beltrami–Childress flow of wavelength λ (k = 2π/λ):

        u = A sin(k z) + C cos(k y),  v = B sin(k x) + A cos(k z),  w = C sin(k y) + B cos(k x).

    Divergence-free (each component is independent of its own coordinate) and a Beltrami field:
    ∇ × u = k u. Periodic with period λ along every axis.
    """

    name: ClassVar[str] = "abc"
    a_mm_s: float = 50.0
    b_mm_s: float = 50.0
    c_mm_s: float = 50.0
    wavelength_mm: float = positive(default=5.0)  # about 3 × 16-voxel windows at 0.1 mm

    def velocity(self, points_mm: Any) -> np.ndarray:
        p = _points(points_mm)
        k = 2.0 * math.pi / self.wavelength_mm
        x, y, z = (k * p[:, c] for c in range(3))
        A, B, C = self.a_mm_s, self.b_mm_s, self.c_mm_s
        return np.column_stack(
            [
                A * np.sin(z) + C * np.cos(y),
                B * np.sin(x) + A * np.cos(z),
                C * np.sin(y) + B * np.cos(x),
            ]
        )


@dataclass(frozen=True)
class CylinderWake(_AboutAxis):
    """Flow past a circular cylinder across the volume (paper Fig. 12: the axis along z, the
    stream along y): inviscid potential flow around the cylinder plus Oseen's linearised wake.

    In the plane across the cylinder, s along the stream and n across it, both from the axis,
    ρ² = s² + n², R = d/2, k = Re_w / (2 d) (Re_w = U d / ν_w the wake's Reynolds number):

        potential (uniform stream + doublet):  u_s = U (1 − R² (s² − n²)/ρ⁴),  u_n = −2 U R² s n/ρ⁴
        Oseen far field of a body of drag coefficient C_D (Q = C_D U d / 2, the wake's volume
        deficit per unit length): a line source φ = (Q/2π) ln ρ and the wake
        w = ∇χ − 2k χ e_s,  χ = (Q/2π) e^{k s} K₀(k ρ)

    Each part is divergence-free outside the axis (∇²φ = 0; ∇²χ − 2k ∂_s χ = 0), so the sum is
    divergence-free everywhere outside the cylinder. Far downstream the wake is the laminar
    Gaussian deficit −Q √(k / (2π s)) exp(−k n² / (2 s)) (half-width √(s/k)); upstream it decays
    like exp(−2 k |s|). Inside the cylinder (ρ < R) the velocity is 0 and :meth:`solid` is True.
    Not a Navier–Stokes solution: no no-slip, the source and the wake let fluid cross the
    cylinder's surface, no shedding (a steady, mean-wake-like field); docs/flows.md says why
    this model and what it leaves out.
    """

    name: ClassVar[str] = "cylinder"
    d_mm: float = positive(default=2.0)  # the paper's cylinder
    u_mm_s: float = 50.0  # free stream: Re_d = 100 in water (ν = 1 mm²/s) with d = 2 mm
    cd: float = 1.4  # drag coefficient near Re_d = 100 (measured 1.3–1.4)
    # the Reynolds number of the wake's spreading, U d / ν_w: 20 gives a mean-wake-like field
    # (reversed flow to 1 d behind the axis, 0.5 U on the centreline at 3 d; docs/flows.md);
    # the laminar value, Re_d itself, gives a far narrower and stronger wake
    re_wake: float = positive(default=20.0)
    axis: Axis = "z"
    stream: Axis = "y"
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    z0_mm: float = 0.0

    def validate(self, source: str) -> None:
        if self.axis == self.stream:
            raise ConfigError(source, "stream", f"must differ from axis (both {self.axis!r})")
        if not self.cd >= 0:
            raise ConfigError(source, "cd", f"must be >= 0 (got {self.cd})")

    def _plane(self, p: np.ndarray) -> tuple[int, int, np.ndarray, np.ndarray]:
        ia, js = _AXIS[self.axis], _AXIS[self.stream]
        jn = 3 - ia - js
        d = p - self._centre()
        return js, jn, d[:, js], d[:, jn]

    def solid(self, points_mm: Any) -> np.ndarray:
        _, _, s, n = self._plane(_points(points_mm))
        return s * s + n * n < (0.5 * self.d_mm) ** 2

    def velocity(self, points_mm: Any) -> np.ndarray:
        from scipy.special import k0e, k1e  # heavy: scipy

        p = _points(points_mm)
        js, jn, s, n = self._plane(p)
        U, R = self.u_mm_s, 0.5 * self.d_mm
        inside = s * s + n * n < R * R
        rho2 = np.where(inside, R * R, s * s + n * n)  # inside: any finite value, zeroed below
        rho = np.sqrt(rho2)
        us = U * (1.0 - R * R * (s * s - n * n) / rho2**2)
        un = -2.0 * U * R * R * s * n / rho2**2
        q = 0.5 * self.cd * U * self.d_mm
        c = q / (2.0 * math.pi)
        us += c * s / rho2  # the source
        un += c * n / rho2
        k = self.re_wake / (2.0 * self.d_mm)
        e = np.exp(k * (s - rho))  # <= 1: e^{ks} K_n(kρ) = e^{k(s-ρ)} K_n e(kρ)
        chi = c * e * k0e(k * rho)
        dk0 = -c * e * k1e(k * rho) * k  # d/dρ of c e^{ks} K0(kρ), times e^{ks}
        chi_s = k * chi + dk0 * s / rho
        chi_n = dk0 * n / rho
        us += chi_s - 2.0 * k * chi
        un += chi_n
        out = np.zeros_like(p)
        out[:, js] = np.where(inside, 0.0, us)
        out[:, jn] = np.where(inside, 0.0, un)
        return out


# --------------------------------------------------------------------------------------------
# specs: text, TOML, canonical form

#: name -> flow class (filled at the bottom of the module)
FLOWS: dict[str, type[Flow]] = {}


def _register(cls: type[Flow]) -> type[Flow]:
    FLOWS[cls.name] = cls
    return cls


def flow_names() -> list[str]:
    return sorted(FLOWS)


def _params(cls: type[Flow]) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls)]


def _flow_class(name: Any, source: str, field: str) -> type[Flow]:
    if not isinstance(name, str) or name not in FLOWS:
        raise ConfigError(
            source, field, f"unknown flow {name!r} (known: {', '.join(flow_names())})"
        )
    return FLOWS[name]


def _build_flow(cls: type[Flow], values: dict[str, Any], source: str, prefix: str) -> Flow:
    known = [f.name for f in _params(cls)]
    for key in values:
        if key not in known:
            raise ConfigError(
                source,
                f"{prefix}{key}",
                f"unknown parameter of flow {cls.name!r} (known: {', '.join(known)})",
            )
    try:
        return build(cls, values, source, prefix.rstrip("."))
    except ConfigError as exc:
        if exc.field.startswith(prefix):
            raise
        # a rule across parameters (Flow.validate) names the bare parameter
        raise ConfigError(source, prefix + exc.field, exc.message) from None


def parse_flow(text: str, source: str = "--flow") -> Flow:
    """A flow from its spec ``NAME`` or ``NAME:key=value,key=value`` (parameters not given take
    their defaults). Errors are :class:`ConfigError` reading ``SOURCE: NAME.KEY: message``."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(source, "flow", f"must be NAME[:key=value,...] (got {text!r})")
    name, _, rest = text.strip().partition(":")
    name = name.strip()
    cls = _flow_class(name, source, "flow")
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for item in rest.split(",") if rest.strip() else []:
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key:
            raise ConfigError(source, name, f"parameter {item!r} is not key=value")
        if key in values:
            raise ConfigError(source, f"{name}.{key}", "given twice")
        tp = hints.get(key)
        if tp is float:
            try:
                values[key] = float(value)
            except ValueError:
                raise ConfigError(
                    source, f"{name}.{key}", f"must be a number (got {value!r})"
                ) from None
        else:
            values[key] = value
    return _build_flow(cls, values, source, f"{name}.")


def flow_from_table(table: Any, source: str = "<config>", path: str = "flow") -> Flow:
    """A flow from a parsed TOML table: ``name`` plus its parameters (errors name
    ``PATH.KEY``)."""
    if not isinstance(table, dict):
        raise ConfigError(source, path, f"must be a table (got {table!r})")
    values = dict(table)
    if "name" not in values:
        raise ConfigError(source, f"{path}.name", f"missing (one of {', '.join(flow_names())})")
    cls = _flow_class(values.pop("name"), source, f"{path}.name")
    return _build_flow(cls, values, source, f"{path}.")


def load_flow(path: str | Path) -> Flow:
    """A flow from the ``[flow]`` table of a TOML file (other tables are refused)."""
    data = load_toml(path)
    unknown = sorted(set(data) - {"flow"})
    if unknown:
        raise ConfigError(path, unknown[0], "unknown table (expected [flow])")
    if "flow" not in data:
        raise ConfigError(path, "flow", "missing (a [flow] table with name = ...)")
    return flow_from_table(data["flow"], str(path), "flow")


def _fmt(value: Any) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def flow_to_text(flow: Flow) -> str:
    """The canonical spec: the name and every parameter, in declaration order, floats in
    round-trip form; ``parse_flow(flow_to_text(f)) == f``."""
    items = ",".join(f"{f.name}={_fmt(getattr(flow, f.name))}" for f in _params(type(flow)))
    return f"{flow.name}:{items}"


# --------------------------------------------------------------------------------------------
# advection


def max_speed(flow: Flow, lo_mm: Any, hi_mm: Any, n: int = 33) -> float:
    """The largest |u| (mm/s) on an n³ grid spanning the box [lo, hi] (corners included)."""
    axes = [np.linspace(a, b, n) for a, b in zip(lo_mm, hi_mm, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return float(np.max(np.linalg.norm(flow.velocity(grid), axis=1)))


class AdvectionError(RuntimeError):
    """The integration could not reach the requested accuracy (a singular flow)."""


#: the Dormand–Prince 5(4) tableau (Dormand & Prince 1980): stages c, a, the 5th-order weights b
#: and the difference e = b - b* to the embedded 4th-order solution
DORMAND_PRINCE = {
    "c": np.array([0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0]),
    "a": [
        [],
        [1 / 5],
        [3 / 40, 9 / 40],
        [44 / 45, -56 / 15, 32 / 9],
        [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729],
        [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656],
        [35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84],
    ],
    "b": np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0]),
    "e": np.array(
        [
            35 / 384 - 5179 / 57600,
            0.0,
            500 / 1113 - 7571 / 16695,
            125 / 192 - 393 / 640,
            -2187 / 6784 + 92097 / 339200,
            11 / 84 - 187 / 2100,
            -1 / 40,
        ]
    ),
}


def advect(
    velocity: Callable[[np.ndarray], np.ndarray],
    points_mm: Any,
    dt_s: float,
    tol_mm: float,
    *,
    stop: Callable[[np.ndarray], np.ndarray] | None = None,
    max_steps: int = 100_000,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Move ``points_mm`` (N, 3) along the steady field ``velocity`` for ``dt_s`` seconds.

    Dormand–Prince 5(4) with a step per point: a step h is accepted when the embedded error
    estimate |y5 − y4| (Euclidean, mm) is at most ``tol_mm · h / dt_s``, so the local errors of
    the accepted steps sum to at most ``tol_mm`` over the interval (error per unit step); the
    5th-order solution is kept (local extrapolation), whose error is smaller than the estimate.
    For flows that do not amplify errors along the way (all here over a PIV dt) the position
    error is then ≲ ``tol_mm``; tests check it against closed-form trajectories.

    ``stop(points) -> bool mask``, when given, retires a point as soon as a stage of its step
    lands where ``stop`` is True (inside a solid body, where the velocity jumps to 0 and no error
    bound holds): the point stays at that stage's position, inside, and is counted in
    ``stopped``.

    Returns the new positions (N, 3) and statistics: ``steps`` (the most steps of a point),
    ``rejected``, ``evaluations`` (velocity evaluations of points), ``stopped``. Raises
    :class:`AdvectionError` when a point needs more than ``max_steps`` steps.
    """
    y = _points(points_mm).copy()
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be finite and > 0 (got {dt_s})")
    if not (math.isfinite(tol_mm) and tol_mm > 0):
        raise ValueError(f"tol_mm must be finite and > 0 (got {tol_mm})")
    n = len(y)
    stats = {"steps": 0, "rejected": 0, "evaluations": 0, "stopped": 0}
    if n == 0:
        return y, stats
    a, b, e = DORMAND_PRINCE["a"], DORMAND_PRINCE["b"], DORMAND_PRINCE["e"]
    t = np.zeros(n)
    h = np.full(n, float(dt_s))
    k1 = velocity(y)
    stats["evaluations"] += n
    active = np.arange(n)
    steps = np.zeros(n, dtype=np.int64)
    for _ in range(max_steps):
        if active.size == 0:
            break
        ya, ha, f1 = y[active], h[active], k1[active]
        hcol = ha[:, None]
        ks = [f1]
        hit = np.zeros(active.size, dtype=bool)
        for stage in range(1, 7):
            inc = sum(a[stage][m] * ks[m] for m in range(stage) if a[stage][m] != 0.0)
            ys = ya + hcol * inc
            if stop is not None:
                now = stop(ys) & ~hit
                y[active[now]] = ys[now]
                hit |= now
            ks.append(velocity(ys))
        stats["evaluations"] += 6 * active.size
        if hit.any():
            stats["stopped"] += int(np.count_nonzero(hit))
            keep = ~hit
            active, ya, ha, hcol = active[keep], ya[keep], ha[keep], hcol[keep]
            ks = [k[keep] for k in ks]
            if active.size == 0:
                break
        y5 = ya + hcol * sum(b[m] * ks[m] for m in range(7) if b[m] != 0.0)
        err = np.linalg.norm(hcol * sum(e[m] * ks[m] for m in range(7)), axis=1)
        allowed = tol_mm * ha / dt_s
        ok = err <= allowed
        acc = active[ok]
        y[acc] = y5[ok]
        k1[acc] = ks[6][ok]  # first-same-as-last: the velocity at the new point
        t[acc] += ha[ok]
        steps[acc] += 1
        stats["rejected"] += int(np.count_nonzero(~ok))
        # next step: the usual controller, 0.9 (allowed/err)^(1/4) (error per unit step ~ h^4)
        with np.errstate(divide="ignore"):
            factor = np.where(err > 0, 0.9 * (allowed / np.maximum(err, 1e-300)) ** 0.25, 5.0)
        factor = np.clip(factor, 0.2, 5.0)
        factor[~ok] = np.minimum(factor[~ok], 0.9)
        hn = ha * factor
        remaining = dt_s - t[active]
        done = remaining <= dt_s * 1e-12
        hn = np.minimum(hn, np.where(done, 1.0, remaining))
        h[active] = hn
        active = active[~done]
    else:
        raise AdvectionError(
            f"{active.size} point(s) need more than {max_steps} steps to reach {tol_mm:g} mm "
            "(a singular flow?)"
        )
    stats["steps"] = int(steps.max())
    return y, stats


for _cls in (Uniform, SolidBodyRotation, LambOseen, Burgers, HillVortex, ABC, CylinderWake):
    _register(_cls)
