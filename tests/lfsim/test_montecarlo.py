"""The analytic tracer against an independent Monte Carlo forward trace.

``lfsim.renderers.analytic`` integrates areas in closed form; here a plain-numpy Monte Carlo traces rays
one by one through the camera of DESIGN.md section 2 and the two are compared pixel by pixel.
The Monte Carlo imports nothing from ``lfsim.camera.optics`` / ``lfsim.renderers.analytic`` beyond the camera's
*primary* parameters (focal lengths, f-number, magnification, pitch, pixel, counts, read from the
configs); every derived quantity (s_o, s_i, D, lens and pixel indices, the ray transfer) is
re-derived below from DESIGN.md:

    object point (u, v) at depth z, L = s_o + z;  aperture point (a, b) uniform in the disc D/2
    theta0 = (a - u) / L;  theta1 = theta0 - a / F_m;  x_mla = a + s_i theta1
    k = floor(x_mla / p + n_lens / 2) (blocked unless 0 <= k < n_lens);  c_k = (k - (n_lens - 1)/2) p
    theta2 = theta1 - (x_mla - c_k) / f_m;  x_sensor = x_mla + s_mu theta2  (s_mu = f_m)
    col = floor(x_sensor / p_x + n_cols / 2);  the same along y for the row

A particle of diameter d is the analytic tracer's model: a uniformly bright axis-aligned square of
side d sqrt(pi) / 2; every ray starts from a uniform point of that square and keeps that start all
the way to the sensor (the analytic tracer drops the start's effect on the sensor position,
<= s_mu (side/2) / L = 0.0033 px for 10 um.  Measured by averaging 80 x 80 exact point PSFs over
the square at z = -3.55 and +1.7 mm: at most 6e-6 of the flux in a pixel, an L1 of 4e-4; with 4e7
MC rays it lifts chi-square per bin to 1.05-1.5, with the 4e6 used here by <= 0.05, < 1 sigma).

Statistics.  With N rays of flux/N each, the count in a pixel is binomial(N, p_i), p_i the analytic
value / flux, so z_i = (mc_i - an_i) / sqrt(an_i (1 - an_i) / N) in flux-fraction units.  Pixels
expected to receive fewer than ``LAM_MIN`` rays are pooled (binomial as well) so that every z is
close to Gaussian, light that misses the MLA or the sensor counts as two more bins, and:

* every |z| must stay below the Bonferroni bound for a family-wise false-alarm rate ``ALPHA``
  (5.2 for 500 bins, 5.5 for 3000); at >= 400 expected rays the true (Poisson-skewed) tail is at
  most twice the Gaussian one at these z, so a correct tracer fails with probability < 2 ALPHA;
* the aggregated chi-square sum(z^2) over k bins, Wilson-Hilferty-transformed to N(0, 1), must
  stay below ``CHI2_Z_MAX`` (one-sided p = 3e-7): catches a small bias spread over many pixels;
* pixels the analytic image says are dark (<= 1e-12 of the flux, or outside its crop) may
  receive no ray for an ideal point, and for a finite particle at most the light of one sliver of
  the brightest pixel as wide as the neglected sensor shift above.

The seeds are fixed, so every run gives the same numbers; the bounds say the seeds were not picked.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers.analytic import render_image, render_psf
from tests.helpers import CONFIGS

#: rays per PSF comparison: 0.5 s of Monte Carlo on 2 cores; a full pixel gets ~1e4 rays
N_RAYS = 4_000_000
#: pixels expected to get fewer rays than this are pooled until each pool reaches it
LAM_MIN = 400.0
#: family-wise false-alarm rate of the per-bin test (Bonferroni over the bins)
ALPHA = 1e-4
#: bound on the Wilson-Hilferty score of the aggregated chi-square
CHI2_Z_MAX = 5.0
#: analytic values at or below this fraction of the flux are "dark" (exact-area residues)
DARK = 1e-12
#: 10 um, the configs' particle
D_PARTICLE = 0.010


# --------------------------------------------------------------------------------------------
# the camera, re-derived from its primary parameters


@dataclass(frozen=True)
class Geometry:
    """Everything the Monte Carlo needs, derived here from DESIGN.md section 2 (mm)."""

    F: float  # main-lens focal length F_m
    s_o: float  # focal plane -> main lens
    s_i: float  # main lens -> MLA
    R: float  # aperture radius D / 2
    p: float  # lens pitch
    f_m: float  # microlens focal length
    s_mu: float  # MLA -> sensor (= f_m)
    px: float  # pixel size
    lenses: tuple[int, int]  # (along x, along y)
    pixels: tuple[int, int]  # (cols, rows)
    # a misaligned MLA, from the config's [mla] rotation_deg and offset_um (docs/conventions.md):
    # lens centres offset + R(rot) q, R(rot) turning +x towards +y; the cells turn with them
    rot: float = 0.0  # radians
    offset: tuple[float, float] = (0.0, 0.0)  # mm

    @classmethod
    def of_config(cls, cfg) -> Geometry:
        """:meth:`of` plus the MLA's misalignment, read from the config's primary fields."""
        g = cls.of(Camera.from_config(cfg))
        return dataclasses.replace(
            g,
            rot=math.radians(cfg.mla.rotation_deg),
            offset=(cfg.mla.offset_um[0] / 1000.0, cfg.mla.offset_um[1] / 1000.0),
        )

    @classmethod
    def of(cls, cam: Camera) -> Geometry:
        F, M = cam.focal_length, cam.magnification
        # 1/s_o + 1/s_i = 1/F and s_i / s_o = -M
        return cls(
            F=F,
            s_o=F * (1.0 - 1.0 / M),
            s_i=F * (1.0 - M),
            R=0.5 * F / cam.f_number,
            p=cam.mla_pitch,
            f_m=cam.mla_focal_length,
            s_mu=cam.mla_focal_length,
            px=cam.pixel,
            lenses=tuple(cam.lenses),
            pixels=tuple(cam.pixels),
        )

    def lens_centre(self, k: int, axis: int) -> float:
        return (k - (self.lenses[axis] - 1) / 2) * self.p

    def object_for_mla(self, m: float, z: float) -> float:
        """Lateral object position whose chief ray (a = 0) crosses the MLA at ``m``."""
        # a = 0: x_mla = s_i theta0 = -s_i u / L
        return -m * (self.s_o + z) / self.s_i

    def sensor_shift_px(self, z: float, diameter: float) -> float:
        """Largest sensor shift (px) of a ray from the edge of the particle's square."""
        half = 0.5 * diameter * math.sqrt(math.pi) / 2
        return self.s_mu * half / (self.s_o + z) / self.px


@pytest.fixture(scope="module")
def paper() -> Camera:
    return Camera.from_config(load_config(CONFIGS / "paper.toml"))


@pytest.fixture(scope="module")
def tiny() -> Camera:
    return Camera.from_config(load_config(CONFIGS / "tiny.toml"))


def test_geometry_is_the_design(paper):
    """The Monte Carlo's own derivation gives DESIGN.md's numbers (Table 2 and 'Derived')."""
    g = Geometry.of(paper)
    assert (g.s_o, g.s_i, 2 * g.R) == pytest.approx((200.0, 200.0, 25.0))
    assert (g.p, g.f_m, g.px) == pytest.approx((0.1, 0.8, 0.0055))
    assert paper.mla_distance == pytest.approx(g.s_mu)  # sensor one f_m behind the MLA
    assert g.lenses == (165, 165) and g.pixels == (3001, 3001)


# --------------------------------------------------------------------------------------------
# the Monte Carlo


@dataclass
class Tally:
    """Where N rays went: a window of pixels, the rest of the sensor, off the sensor, off the MLA."""

    n: int
    row0: int
    col0: int
    counts: np.ndarray  # (h, w) int64 rays per pixel of the window
    outside_window: int = 0  # reached the sensor outside the window
    off_sensor: int = 0  # passed a lens, landed outside the sensor
    off_mla: int = 0  # crossed the MLA plane outside the lens array
    lens_x: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # rays per x lens


def mc_trace(
    g: Geometry,
    x0: float,
    y0: float,
    z: float,
    diameter: float,
    n: int,
    rng: np.random.Generator,
    window: tuple[int, int, int, int],
    *,
    chunk: int = 1 << 19,
) -> Tally:
    """Trace ``n`` rays of one particle; ``window`` = (row0, col0, h, w) of the pixels to keep."""
    row0, col0, h, w = window
    side = diameter * math.sqrt(math.pi) / 2
    L = g.s_o + z
    t = Tally(n, row0, col0, np.zeros((h, w), np.int64), lens_x=np.zeros(g.lenses[0], np.int64))
    done = 0
    while done < n:
        m = min(chunk, n - done)
        done += m
        r = g.R * np.sqrt(rng.random(m))
        phi = 2.0 * np.pi * rng.random(m)
        aps = (r * np.cos(phi), r * np.sin(phi))
        # where in the particle's square each ray starts (the square turns with the lenses)
        start = [side * (rng.random(m) - 0.5) if side > 0 else 0.0 for _ in range(2)]
        if g.rot != 0.0 and side > 0:
            cr, sr = math.cos(g.rot), math.sin(g.rot)
            start = [cr * start[0] - sr * start[1], sr * start[0] + cr * start[1]]
        thetas, mlas = [], []
        for axis, (u0, ap) in enumerate(((x0, aps[0]), (y0, aps[1]))):
            u = u0 + start[axis] if side > 0 else np.full(m, u0)
            theta0 = (ap - u) / L
            theta1 = theta0 - ap / g.F
            thetas.append(theta1)
            mlas.append(ap + g.s_i * theta1)
        # the lens: its cell in the array's own frame, R(-rot) (x_mla - offset)
        qx, qy = mlas[0] - g.offset[0], mlas[1] - g.offset[1]
        if g.rot != 0.0:
            cr, sr = math.cos(g.rot), math.sin(g.rot)
            qx, qy = cr * qx + sr * qy, -sr * qx + cr * qy
        ks = [
            np.floor(q / g.p + g.lenses[axis] / 2).astype(np.int64)
            for axis, q in enumerate((qx, qy))
        ]
        lat = [(k - (g.lenses[axis] - 1) / 2) * g.p for axis, k in enumerate(ks)]
        if g.rot != 0.0:
            lat = [cr * lat[0] - sr * lat[1], sr * lat[0] + cr * lat[1]]
        on_mla = np.ones(m, dtype=bool)
        index = []
        for axis in (0, 1):
            n_lens = g.lenses[axis]
            k = ks[axis]
            on_mla &= (k >= 0) & (k < n_lens)
            c = g.offset[axis] + lat[axis]
            theta2 = thetas[axis] - (mlas[axis] - c) / g.f_m
            x_s = mlas[axis] + g.s_mu * theta2
            index.append(np.floor(x_s / g.px + g.pixels[axis] / 2).astype(np.int64))
        kx = ks[0]
        col, row = index
        t.lens_x += np.bincount(kx[on_mla], minlength=g.lenses[0])
        on_sensor = on_mla & (col >= 0) & (col < g.pixels[0]) & (row >= 0) & (row < g.pixels[1])
        t.off_mla += int(m - on_mla.sum())
        t.off_sensor += int((on_mla & ~on_sensor).sum())
        rr, cc = row[on_sensor] - row0, col[on_sensor] - col0
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        t.outside_window += int((~inside).sum())
        t.counts += np.bincount(rr[inside] * w + cc[inside], minlength=h * w).reshape(h, w)
    return t


# --------------------------------------------------------------------------------------------
# the comparison


def _z_bound(k: int, alpha: float = ALPHA) -> float:
    """Two-sided Gaussian z whose Bonferroni family-wise rate over ``k`` tests is ``alpha``."""
    target = alpha / k
    lo, hi = 0.0, 40.0
    for _ in range(200):  # bisection on erfc(z / sqrt 2) = target
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if math.erfc(mid / math.sqrt(2.0)) > target else (lo, mid)
    return hi


@dataclass
class Verdict:
    ok: bool
    message: str
    worst_z: float
    z_bound: float
    chi2_z: float
    bins: int
    dark_rays: int
    dark_allowed: int
    z: dict[str, float]  # the z of the named extra bins (off sensor, off MLA)


def _compare(
    expected: np.ndarray,
    counts: np.ndarray,
    labels: list[str],
    n: int,
    ray_flux: float,
    dark_allowed: int,
) -> Verdict:
    """Compare MC ``counts`` with ``expected`` rays (analytic value / ray flux) bin by bin.

    ``n`` is the number of rays; the variance of a bin is lam (1 - lam / n), exact for one
    particle and an upper bound for several particles traced with equal ray flux.
    """
    lam = np.asarray(expected, dtype=np.float64)
    cnt = np.asarray(counts, dtype=np.float64)
    dark = lam <= DARK * n
    dark_rays = int(cnt[dark].sum())
    lit = np.nonzero(~dark)[0]
    lit = lit[np.argsort(lam[lit], kind="stable")]
    groups: list[list[int]] = []
    acc: list[int] = []
    total = 0.0
    for i in lit:  # ascending: pool the faint bins until each pool expects LAM_MIN rays
        acc.append(int(i))
        total += lam[i]
        if total >= LAM_MIN:
            groups.append(acc)
            acc, total = [], 0.0
    if acc:
        if groups:
            groups[-1].extend(acc)
        else:
            groups.append(acc)
    g_lam = np.array([lam[g].sum() for g in groups])
    g_cnt = np.array([cnt[g].sum() for g in groups])
    z = (g_cnt - g_lam) / np.sqrt(g_lam * np.maximum(1.0 - g_lam / n, 1e-300))
    k = len(groups)
    bound = _z_bound(k)
    worst = int(np.argmax(np.abs(z)))
    chi2 = float(np.sum(z * z))
    chi2_z = ((chi2 / k) ** (1 / 3) - (1 - 2 / (9 * k))) / math.sqrt(2 / (9 * k))
    extras = {}  # each named non-pixel bin on its own, pooled or not
    for i, lab in enumerate(labels):
        if not lab.startswith("pixel"):
            if lam[i] > 0:
                extras[lab] = float((cnt[i] - lam[i]) / math.sqrt(lam[i] * (1.0 - lam[i] / n)))
            else:
                extras[lab] = math.inf if cnt[i] > 0 else 0.0

    g = groups[worst]
    where = labels[g[0]] if len(g) == 1 else f"{len(g)} pooled faint pixels"
    message = (
        f"worst bin: {where}: z = {z[worst]:+.2f} (bound {bound:.2f} over {k} bins), "
        f"analytic {g_lam[worst] * ray_flux:.6e} vs MC {g_cnt[worst] * ray_flux:.6e} "
        f"(flux units, {g_lam[worst]:.0f} vs {g_cnt[worst]:.0f} rays of {n}); "
        f"chi-square {chi2:.1f} on {k} bins, Wilson-Hilferty z = {chi2_z:+.2f} "
        f"(bound {CHI2_Z_MAX}); MC rays in analytically dark pixels: {dark_rays} "
        f"(allowed {dark_allowed})"
    )
    if dark_rays:
        d = np.nonzero(dark)[0]
        j = int(d[np.argmax(cnt[d])])
        message += f", most in {labels[j]}: {cnt[j]:.0f} rays, analytic {lam[j] * ray_flux:.3e}"
    ok = abs(z[worst]) < bound and chi2_z < CHI2_Z_MAX and dark_rays <= dark_allowed
    return Verdict(ok, message, float(z[worst]), bound, chi2_z, k, dark_rays, dark_allowed, extras)


def _dark_allowance(g: Geometry, z: float, diameter: float, peak: float, n: int) -> int:
    """Rays a dark pixel may get: none for an ideal point (the MC is then the analytic model
    exactly); for a particle, one sliver of the brightest pixel (``peak``, flux fraction) as wide
    as the sensor shift the analytic tracer neglects (0.0033 px for 10 um)."""
    if diameter == 0:
        return 0
    return int(math.ceil(n * peak * g.sensor_shift_px(z, diameter)))


def psf_verdict(
    cam: Camera, x, y, z, d, *, seed: int, n: int = N_RAYS, mc_diameter=None, geometry=None
):
    """(analytic Psf, MC Tally, Verdict) for one particle of unit flux (``geometry``: the MC's
    own camera, by default :meth:`Geometry.of` ``cam``, an aligned MLA)."""
    g = Geometry.of(cam) if geometry is None else geometry
    psf = render_psf(cam, x, y, z, d, flux=1.0)
    h, w = psf.image.shape
    rng = np.random.default_rng(seed)
    mc_d = d if mc_diameter is None else mc_diameter
    # one pixel of margin around the crop: rays there are dark by construction
    window = (psf.row0 - 1, psf.col0 - 1, h + 2, w + 2)
    t = mc_trace(g, x, y, z, mc_d, n, rng, window)
    an = np.zeros((h + 2, w + 2))
    an[1:-1, 1:-1] = psf.image
    rows, cols = np.indices(an.shape)
    labels = [
        f"pixel (row {r + window[0]}, col {c + window[1]})"
        for r, c in zip(rows.ravel(), cols.ravel(), strict=True)
    ]
    labels += ["rest of the sensor", "off the sensor", "off the MLA"]
    expected = np.concatenate(
        [an.ravel() * n, [0.0, psf.stats.flux_off_sensor * n, psf.stats.flux_off_mla * n]]
    )
    counts = np.concatenate([t.counts.ravel(), [t.outside_window, t.off_sensor, t.off_mla]])
    peak = float(psf.image.max()) if psf.image.size else 0.0
    v = _compare(expected, counts, labels, n, 1.0 / n, _dark_allowance(g, z, mc_d, peak, n))
    return psf, t, v


def _check_bookkeeping(psf, flux: float = 1.0) -> None:
    s = psf.stats
    assert psf.image.sum() == pytest.approx(s.flux_on_sensor, rel=1e-12, abs=1e-15)
    assert s.flux_on_sensor + s.flux_off_sensor + s.flux_off_mla == pytest.approx(flux, rel=1e-12)
    assert psf.image.min() >= 0.0
    if s.flux_off_mla < 1e-12 and s.flux_off_sensor == 0:
        # the pixel areas tile the aperture exactly
        assert s.flux_on_sensor == pytest.approx(flux, rel=1e-12)


# --------------------------------------------------------------------------------------------
# the cases

# Lateral positions given as where the chief ray meets the MLA are converted with
# Geometry.object_for_mla (the image is inverted: an object at +x images at -x).
# kind "mla": (m_x, m_y) on the MLA;  kind "obj": (x, y) in object space.
CASES = {
    # focal plane, over the centre of lens (100, 75): one full sub-image
    "focus-lens-centre-point": ("mla", 1.8, -0.7, 0.0, 0.0),
    "focus-lens-centre-10um": ("mla", 1.8, -0.7, 0.0, D_PARTICLE),
    # focal plane, 2 um inside the edge between lenses 82 and 83: the particle splits its light
    "focus-2um-from-edge-10um": ("mla", 0.05 - 0.002, 0.3, 0.0, D_PARTICLE),
    "z+1.7-10um": ("obj", 0.537, -1.234, 1.7, D_PARTICLE),
    "z-1.7-10um": ("obj", -2.713, 3.141, -1.7, D_PARTICLE),
    "z+1.7-point": ("obj", 0.537, -1.234, 1.7, 0.0),
    "z+1.7-lens-edge-10um": ("mla", 0.05, 0.4321, 1.7, D_PARTICLE),
    "z+3.55-10um": ("obj", 1.234, 0.4321, 3.55, D_PARTICLE),
    "z-3.55-10um": ("obj", -0.777, -2.2, -3.55, D_PARTICLE),
    "z-3.55-point": ("obj", -0.777, -2.2, -3.55, 0.0),
    "z+10-10um": ("obj", 0.31, -0.62, 10.0, D_PARTICLE),
    # 1 um from focus on a lens corner: four lenses share the light
    "corner-z1e-3-point": ("mla", 0.05, -0.15, 1e-3, 0.0),
    "corner-z1e-3-10um": ("mla", 0.05, -0.15, 1e-3, D_PARTICLE),
}

# which of the two extra bins each edge case must exercise: name -> (off sensor, off MLA)
EDGE_CASES = {
    # over the last lens (164) at focus: its sub-image (centred 8.233 mm) spills past the
    # sensor's edge at 8.2528 mm
    "last-lens-off-sensor-10um": ("mla", 8.2, 0.35, 0.0, D_PARTICLE, (True, False)),
    # blur disc (0.44 mm) straddling the MLA's edge at +8.25 mm: 64 % of it misses the MLA
    # (what passes the last lens enters it from the inside and stays on the sensor)
    "off-mla-x-z+3.55-10um": ("mla", 8.3, -1.1, 3.55, D_PARTICLE, (False, True)),
    # the same at the -y edge, near focus behind the plane, ideal point
    "off-mla-y-z-3.55-point": ("mla", 0.77, -8.32, -3.55, 0.0, (True, True)),
    # a sensor corner, both axes cut: light misses the MLA and leaves the sensor
    "sensor-corner-z-1.7-10um": ("mla", -8.21, 8.19, -1.7, D_PARTICLE, (True, True)),
}


def _position(cam, kind, a, b, z):
    if kind == "obj":
        return a, b
    g = Geometry.of(cam)
    return g.object_for_mla(a, z), g.object_for_mla(b, z)


@pytest.mark.parametrize("name", list(CASES))
def test_psf_matches_monte_carlo(paper, name):
    kind, a, b, z, d = CASES[name]
    x, y = _position(paper, kind, a, b, z)
    psf, t, v = psf_verdict(paper, x, y, z, d, seed=1000 + list(CASES).index(name))
    _check_bookkeeping(psf)
    assert v.ok, f"{name}: {v.message}"
    # nothing is lost in these cases, by either method (flux_off_mla is the remainder
    # flux - on - off sensor: ~1e-15 of rounding)
    assert psf.stats.flux_off_sensor == 0 and psf.stats.flux_off_mla < 1e-12
    assert t.off_sensor == 0 and t.off_mla == 0 and t.outside_window == 0


@pytest.mark.parametrize("name", list(EDGE_CASES))
def test_light_leaving_sensor_or_mla_matches_monte_carlo(paper, name):
    kind, a, b, z, d, (want_off_sensor, want_off_mla) = EDGE_CASES[name]
    x, y = _position(paper, kind, a, b, z)
    psf, t, v = psf_verdict(paper, x, y, z, d, seed=2000 + list(EDGE_CASES).index(name))
    _check_bookkeeping(psf)
    assert v.ok, f"{name}: {v.message}"
    s = psf.stats
    # the case really exercises what it claims (several percent of the light) ...
    assert (s.flux_off_sensor > 0.01) == want_off_sensor, s
    assert (s.flux_off_mla > 0.01) == want_off_mla, s
    # ... and the analytic fractions agree with the MC's within 5 binomial sigma (one test each)
    n = t.n
    for label, an, mc in (
        ("off the sensor", s.flux_off_sensor, t.off_sensor / n),
        ("off the MLA", s.flux_off_mla, t.off_mla / n),
        ("on the sensor", s.flux_on_sensor, (n - t.off_sensor - t.off_mla) / n),
    ):
        sigma = math.sqrt(max(an * (1 - an), 1.0 / n) / n)
        assert abs(mc - an) < 5 * sigma, f"{name}: {label}: analytic {an:.6f}, MC {mc:.6f}"


def test_tiny_camera_edge_loses_light_off_the_mla_only(tiny):
    """On the tiny camera (11 lenses, 201 px) a sub-image can never leave the sensor: with
    matched f-numbers a ray in lens k lands within s_mu (p/2 + R) / s_i = 50.2 um of
    c_k, and the last lens's c_k = 0.5 mm + 50.2 um < 552.75 um, the sensor's half-width. So a
    particle near the sensor's edge loses light off the MLA, never off the sensor: both methods
    must agree on both numbers."""
    g = Geometry.of(tiny)
    reach = g.lens_centre(g.lenses[0] - 1, 0) + g.s_mu * (g.p / 2 + g.R) / g.s_i
    assert reach < 0.5 * g.pixels[0] * g.px
    for i, (m_x, m_y, z) in enumerate([(0.53, -0.21, -2.0), (-0.52, 0.55, 3.55), (0.5, 0.5, 10.0)]):
        x, y = g.object_for_mla(m_x, z), g.object_for_mla(m_y, z)
        psf, t, v = psf_verdict(tiny, x, y, z, D_PARTICLE, seed=3000 + i, n=N_RAYS // 2)
        _check_bookkeeping(psf)
        assert v.ok, f"tiny edge {i}: {v.message}"
        assert psf.stats.flux_off_sensor == 0 and t.off_sensor == 0
        assert psf.stats.flux_off_mla > 0.05
        assert "off the MLA" in v.z and abs(v.z["off the MLA"]) < 5


def test_particle_split_between_two_lenses_at_focus(paper):
    """At focus a 10 um particle 2 um from a lens edge splits its light by its square's area:
    (h - 2 um) / (2 h) onto the far lens, h = 5 um sqrt(pi) / 2. The MC's own lens tally must
    show it (validating the reference) and the analytic PSF must agree with the MC."""
    g = Geometry.of(paper)
    x, y = g.object_for_mla(0.05 - 0.002, 0.0), g.object_for_mla(0.3, 0.0)
    psf, t, v = psf_verdict(paper, x, y, 0.0, D_PARTICLE, seed=4000)
    assert v.ok, v.message
    h = 0.5 * D_PARTICLE * math.sqrt(math.pi) / 2
    want = (h - 0.002) / (2 * h)  # 0.2743
    n = t.n
    far = t.lens_x[83] / n
    assert t.lens_x.sum() == n and t.lens_x[82] + t.lens_x[83] == n
    assert abs(far - want) < 5 * math.sqrt(want * (1 - want) / n), (far, want)
    # the far lens's sub-image lies right of the near one's: columns >= 1510 hold its light
    # except for the thin cap of the near sub-image in column 1509 (checked through the MC)
    col_split = 1510 - psf.col0
    an_far = psf.image[:, col_split:].sum()
    mc_far = t.counts[:, col_split + 1 :].sum() / n
    assert an_far == pytest.approx(mc_far, abs=5 * math.sqrt(an_far / n))
    assert 0.2 < an_far < want


def test_render_image_matches_monte_carlo(tiny):
    """A small field on the tiny camera: overlapping PSFs, both diameters, one partly off the
    MLA. Every particle is traced with rays of the same flux (1e-6), so the image in rays is a
    sum of binomials whose variance lam (1 - lam / N) bounds from above."""
    table = np.array(
        [
            [0.10, -0.15, 0.0, D_PARTICLE, 1.0],
            [-0.20, 0.05, 1.7, D_PARTICLE, 0.5],
            [0.05, 0.20, -3.55, 0.0, 2.0],
            [0.23, 0.21, 3.55, D_PARTICLE, 1.5],
            [-0.50, -0.30, -2.0, D_PARTICLE, 1.0],  # images at +0.5 mm: partly off the MLA
            [0.0, 0.0, 1e-4, D_PARTICLE, 0.7],
        ]
    )
    ray_flux = 1e-6
    g = Geometry.of(tiny)
    image, stats = render_image(tiny, table)
    cols, rows = tiny.pixels
    assert image.shape == (rows, cols)
    rng = np.random.default_rng(5000)
    counts = np.zeros((rows, cols), np.int64)
    off_sensor = off_mla = n_total = 0
    for x, y, z, d, flux in table:
        n = int(round(flux / ray_flux))
        t = mc_trace(g, x, y, z, d, n, rng, (0, 0, rows, cols))
        assert t.outside_window == 0
        counts += t.counts
        off_sensor += t.off_sensor
        off_mla += t.off_mla
        n_total += n
    assert stats.flux_total == pytest.approx(table[:, 4].sum())
    assert image.sum() == pytest.approx(stats.flux_on_sensor, rel=1e-12)
    assert stats.flux_off_mla > 0.05 and stats.flux_off_sensor == 0
    labels = [f"pixel (row {r}, col {c})" for r, c in np.ndindex(rows, cols)]
    labels += ["off the sensor", "off the MLA"]
    expected = (
        np.concatenate([image.ravel(), [stats.flux_off_sensor, stats.flux_off_mla]]) / ray_flux
    )
    got = np.concatenate([counts.ravel(), [off_sensor, off_mla]])
    peak = image.max() / ray_flux / n_total
    allowed = int(math.ceil(n_total * peak * g.sensor_shift_px(-3.55, D_PARTICLE)))
    v = _compare(expected, got, labels, n_total, ray_flux, allowed)
    assert v.ok, v.message
    assert abs(v.z["off the MLA"]) < 5


# --------------------------------------------------------------------------------------------
# the criterion has teeth


def test_criterion_rejects_a_point_for_a_particle(paper):
    """The MC of an *ideal point* against the analytic *10 um* PSF, at z = 1.7 mm on a lens
    edge, where DESIGN.md says the particle softens the lens cuts by about half a pixel: the
    same criterion must call them different, by a wide margin."""
    g = Geometry.of(paper)
    z = 1.7
    x, y = g.object_for_mla(0.05, z), g.object_for_mla(0.4321, z)
    _, _, v = psf_verdict(paper, x, y, z, D_PARTICLE, seed=6000, mc_diameter=0.0)
    assert not v.ok, v.message
    assert abs(v.worst_z) > 2 * v.z_bound, v.message
    assert v.chi2_z > 2 * CHI2_Z_MAX, v.message
    # and the honest comparison with the same seed passes (the difference is the particle)
    _, _, ok = psf_verdict(paper, x, y, z, D_PARTICLE, seed=6000)
    assert ok.ok, ok.message


def test_criterion_rejects_a_one_percent_flux_error(paper):
    """A subtler fault: the analytic image scaled by 1.01 (1 % of the light lost or gained, e.g.
    a wrong aperture normalisation) must be caught, here by the chi-square over ~500 bins."""
    psf, t, _ = psf_verdict(paper, 1.234, 0.4321, 3.55, D_PARTICLE, seed=7000)
    n = t.n
    h, w = psf.image.shape
    an = np.zeros((h + 2, w + 2))
    an[1:-1, 1:-1] = psf.image * 1.01
    labels = [f"pixel {i}" for i in range(an.size)]
    v = _compare(an.ravel() * n, t.counts.ravel(), labels, n, 1.0 / n, 10**9)
    assert not v.ok, v.message


def test_z_bound():
    assert _z_bound(1) == pytest.approx(3.8906, abs=1e-3)  # two-sided 1e-4
    assert 5.1 < _z_bound(500) < 5.3
    assert 5.4 < _z_bound(3000) < 5.6


def test_helper_message_names_the_worst_pixel():
    lam = np.array([1e4, 1e4, 0.0, 5.0])
    cnt = np.array([1e4, 1e4 + 900, 3, 5])
    labels = ["pixel (row 1, col 2)", "pixel (row 1, col 3)", "pixel (row 9, col 9)", "off the MLA"]
    v = _compare(lam, cnt, labels, 10**6, 1e-6, 0)
    assert not v.ok
    assert "pixel (row 1, col 3)" in v.message and "z = +9.05" in v.message
    assert "dark pixels: 3 (allowed 0), most in pixel (row 9, col 9): 3 rays" in v.message


# --------------------------------------------------------------------------------------------
# a misaligned MLA (configs/tiny-misaligned.toml: rotated 0.7 deg, shifted (13, -7) um)
#
# The same test, the same bounds: the Monte Carlo re-derives the rotated, shifted lattice from
# the config's rotation_deg and offset_um (Geometry.of_config) and looks the lens up in 2-D;
# the analytic tracer takes its other path (lfsim.renderers.analytic, "a rotated MLA"). Positions given
# as "lat" are points of the MLA in the array's own frame (lattice coordinates, lens centres at
# multiples of the pitch), so that the cases sit on the rotated lenses' centres, edges, corners.

MISALIGNED = {
    "focus-lens-centre-point": ("lat", 0.1, -0.2, 0.0, 0.0),
    "focus-lens-centre-10um": ("lat", 0.1, -0.2, 0.0, D_PARTICLE),
    # 2 um inside the (rotated) edge between two lenses: the particle splits its light
    "focus-2um-from-edge-10um": ("lat", 0.05 - 0.002, 0.1, 0.0, D_PARTICLE),
    "corner-z1e-3-point": ("lat", 0.05, -0.15, 1e-3, 0.0),
    "corner-z1e-3-10um": ("lat", 0.05, -0.15, 1e-3, D_PARTICLE),
    "z+1.7-10um": ("obj", 0.137, -0.234, 1.7, D_PARTICLE),
    "z-1.7-point": ("obj", -0.113, 0.141, -1.7, 0.0),
    "z-3.55-10um": ("obj", -0.077, -0.12, -3.55, D_PARTICLE),
    "z+3.55-point": ("obj", 0.0234, 0.0432, 3.55, 0.0),
    # near the array's edge: light misses the (rotated) MLA
    "edge-z-2-10um": ("lat", 0.53, -0.21, -2.0, D_PARTICLE),
}


@pytest.fixture(scope="module")
def misaligned_cfg():
    return load_config(CONFIGS / "tiny-misaligned.toml")


def _misaligned_position(g: Geometry, kind, a, b, z):
    if kind == "obj":
        return a, b
    cr, sr = math.cos(g.rot), math.sin(g.rot)
    m_x = g.offset[0] + cr * a - sr * b
    m_y = g.offset[1] + sr * a + cr * b
    return g.object_for_mla(m_x, z), g.object_for_mla(m_y, z)


@pytest.mark.parametrize("name", list(MISALIGNED))
def test_misaligned_psf_matches_monte_carlo(misaligned_cfg, name):
    cam = Camera.from_config(misaligned_cfg)
    g = Geometry.of_config(misaligned_cfg)
    assert g.rot == pytest.approx(math.radians(0.7))
    assert g.offset == pytest.approx((0.013, -0.007), rel=1e-15)
    kind, a, b, z, d = MISALIGNED[name]
    x, y = _misaligned_position(g, kind, a, b, z)
    psf, t, v = psf_verdict(
        cam, x, y, z, d, seed=5000 + list(MISALIGNED).index(name), n=N_RAYS // 2, geometry=g
    )
    _check_bookkeeping(psf)
    assert v.ok, f"{name}: {v.message}"
    if name.startswith("edge"):
        assert psf.stats.flux_off_mla > 0.05 and "off the MLA" in v.z
        assert abs(v.z["off the MLA"]) < 5
    else:
        assert psf.stats.flux_off_mla < 1e-12 and t.off_mla == 0


def test_misaligned_criterion_rejects_the_aligned_camera(misaligned_cfg, tiny):
    """The test has the power to see the misalignment: the aligned camera's exact PSF fails
    against the misaligned camera's Monte Carlo (and the misaligned camera's passes)."""
    g = Geometry.of_config(misaligned_cfg)
    x, y = 0.137, -0.234
    _, _, v = psf_verdict(tiny, x, y, 1.7, D_PARTICLE, seed=5100, n=N_RAYS // 2, geometry=g)
    assert not v.ok, v.message
