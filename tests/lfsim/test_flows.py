"""lfsim.fields.flows: the known flows against their formulas (known values, symmetries, zero
divergence), the spec parser and its errors, and the adaptive Runge–Kutta advection against
closed-form trajectories."""

import math

import numpy as np
import pytest

from lfsim.common.settings import ConfigError
from lfsim.fields import flows as F

#: a length scale per flow (mm) for the finite-difference step and the sampling box
SCALE = {
    "uniform": 1.0,
    "rotation": 1.0,
    "lamb-oseen": 1.0,  # r_c
    "burgers": 1.0,  # r_c
    "hill": 3.0,  # a
    "abc": 5.0 / (2 * math.pi),  # 1/k
    "cylinder": 0.2,  # 1/k of the wake (k = re_wake / (2 d) = 5 /mm)
}


def test_every_flow_is_registered_and_parses_from_its_name_with_defaults():
    assert F.flow_names() == sorted(SCALE)
    for name, cls in F.FLOWS.items():
        f = F.parse_flow(name)
        assert isinstance(f, cls) and f == cls() and f.name == name
        v = f.velocity(np.zeros((4, 3)) + 5.0)
        assert v.shape == (4, 3) and v.dtype == np.float64 and np.all(np.isfinite(v))


@pytest.mark.parametrize("name", sorted(SCALE))
def test_canonical_text_round_trips(name):
    f = F.parse_flow(name)
    text = F.flow_to_text(f)
    assert text.startswith(f"{name}:") and F.parse_flow(text) == f
    # every parameter is in it, so a default changed later cannot change a recorded run
    assert text.count("=") == len(F.dataclasses.fields(f))


def test_spec_toml_table_and_file_give_the_same_flow(tmp_path):
    f = F.parse_flow("lamb-oseen:gamma_mm2_s=800, rc_mm=1.5,axis=x,y0_mm=-2")
    assert (f.gamma_mm2_s, f.rc_mm, f.axis, f.y0_mm, f.x0_mm) == (800.0, 1.5, "x", -2.0, 0.0)
    t = F.flow_from_table({"name": "lamb-oseen", "gamma_mm2_s": 800, "rc_mm": 1.5, "axis": "x",
                           "y0_mm": -2})  # fmt: skip
    assert t == f
    p = tmp_path / "flow.toml"
    p.write_text(
        '[flow]\nname = "lamb-oseen"\ngamma_mm2_s = 800\nrc_mm = 1.5\naxis = "x"\ny0_mm = -2\n'
    )
    assert F.load_flow(p) == f


#: a bad spec | the field its ConfigError names | words of its message (which may hold "|")
BAD_SPECS = """
vortex                     | flow                   | unknown flow 'vortex' (known: abc, burgers, cylinder
lamb-oseen:gama_mm2_s=1    | lamb-oseen.gama_mm2_s  | unknown parameter of flow
lamb-oseen:gamma_mm2_s=nan | lamb-oseen.gamma_mm2_s | must be finite
uniform:u_mm_s=inf         | uniform.u_mm_s         | must be finite
uniform:u_mm_s=fast        | uniform.u_mm_s         | must be a number
lamb-oseen:rc_mm=0         | lamb-oseen.rc_mm       | must be > 0
burgers:alpha_1_s=-1       | burgers.alpha_1_s      | must be > 0
rotation:axis=w            | rotation.axis          | must be one of 'x' | 'y' | 'z'
cylinder:axis=y            | cylinder.stream        | must differ from axis
uniform:u_mm_s=1,u_mm_s=2  | uniform.u_mm_s         | given twice
uniform:u_mm_s             | uniform                | is not key=value
                           | flow                   | must be NAME
"""


def _rows(table):
    """The rows of a text table: three cells split at the first two "|", stripped."""
    return [tuple(c.strip() for c in line.split("|", 2)) for line in table.splitlines() if line]


@pytest.mark.parametrize("spec, field, words", _rows(BAD_SPECS))
def test_bad_specs_name_the_flow_and_the_parameter(spec, field, words):
    with pytest.raises(ConfigError) as err:
        F.parse_flow(spec)
    assert err.value.source == "--flow" and err.value.field == field
    assert words in err.value.message


def test_bad_toml_flows_name_the_file_and_the_key(tmp_path):
    p = tmp_path / "f.toml"
    for text, match in [
        ('[flow]\nname = "hill"\na_mm = nan\n', r"f.toml: flow.a_mm: must be finite"),
        ('[flow]\nname = "hill"\nradius = 1\n', r"flow.radius: unknown parameter of flow 'hill'"),
        ("[flow]\nu_mm_s = 1\n", r"flow.name: missing"),
        ('[flow]\nname = "hill"\n[camera]\nx = 1\n', r"camera: unknown table"),
    ]:
        p.write_text(text)
        with pytest.raises(ConfigError, match=match):
            F.load_flow(p)


# --------------------------------------------------------------------------------------------
# divergence


def _jacobian(flow, p, h):
    """(N, 3, 3) central-difference Jacobian du_i/dx_j."""
    jac = np.empty((len(p), 3, 3))
    for j in range(3):
        dp = np.zeros(3)
        dp[j] = h
        jac[:, :, j] = (flow.velocity(p + dp) - flow.velocity(p - dp)) / (2 * h)
    return jac


def _away_from_kinks(name, flow, p, h):
    if name == "hill":  # the velocity gradient jumps on the sphere R = a
        return np.abs(np.linalg.norm(p, axis=1) - flow.a_mm) > 5 * h
    if name == "cylinder":  # the velocity is 0 inside the cylinder
        return np.hypot(p[:, 0], p[:, 1]) > 0.5 * flow.d_mm + 5 * h
    return np.ones(len(p), bool)


@pytest.mark.parametrize("name", sorted(SCALE))
def test_divergence_is_zero_by_central_differences(name):
    """|∇·u| ≤ 1e-6 |∇u| (the Jacobian's Frobenius norm) at 2000 random points of a 14 × 14 × 7
    mm box (the paper's volume). Why 1e-6: central differences with h = 1e-4 L (L the flow's
    smallest length scale, SCALE) err by ~ (h/L)²/6 = 2e-9 relative to the gradient, round-off
    by ~ 1e-16 |u| / h ≈ 1e-12 |u| / L; a real divergence (e.g. a Gaussian wake deficit
    without its cross-flow) is of the order of the gradient itself."""
    flow = F.parse_flow(name)
    rng = np.random.default_rng(7)
    p = (rng.random((2000, 3)) - 0.5) * np.array([14.1, 14.1, 7.1])
    if name == "cylinder":
        p[:, 1] = rng.random(2000) * 14.0 - 2.0  # mostly downstream, where the wake is
    h = 1e-4 * SCALE[name]
    p = p[_away_from_kinks(name, flow, p, h)]
    jac = _jacobian(flow, p, h)
    div = np.trace(jac, axis1=1, axis2=2)
    grad = np.linalg.norm(jac, axis=(1, 2))
    scale = np.maximum(grad, 1e-3 * np.abs(flow.velocity(p)).max() / SCALE[name])
    worst = int(np.argmax(np.abs(div) / scale))
    assert abs(div[worst]) <= 1e-6 * scale[worst], (p[worst], div[worst], grad[worst])


def test_a_compressible_field_fails_the_divergence_check():
    """The check above can fail: a Gaussian deficit without its cross-flow is not solenoidal."""

    class Deficit(F.Flow):
        def velocity(self, points_mm):
            p = np.asarray(points_mm)
            u = np.zeros_like(p)
            u[:, 1] = 50 * (1 - np.exp(-(p[:, 0] ** 2) / (1 + 0.1 * np.abs(p[:, 1]))))
            return u

    p = np.random.default_rng(1).random((100, 3)) * 4 + 1
    jac = _jacobian(Deficit(), p, 1e-4)
    div = np.trace(jac, axis1=1, axis2=2)
    assert np.max(np.abs(div) / np.linalg.norm(jac, axis=(1, 2))) > 1e-2


# --------------------------------------------------------------------------------------------
# known values and symmetries


def at(flow, *points):
    return flow.velocity(np.array(points, dtype=float))


def test_uniform_and_rotation_known_values():
    f = F.parse_flow("uniform:u_mm_s=1,v_mm_s=-2,w_mm_s=3")
    np.testing.assert_array_equal(at(f, (0, 0, 0), (9, -9, 3)), [[1, -2, 3]] * 2)
    r = F.parse_flow("rotation:omega_rad_s=2,axis=z,x0_mm=1,y0_mm=1")
    np.testing.assert_allclose(
        at(r, (2, 1, 5), (1, 2, -5), (1, 1, 0)), [[0, 2, 0], [-2, 0, 0], [0, 0, 0]]
    )
    # right-handed about every axis: e_x × e_y = e_z, e_y × e_z = e_x, e_z × e_x = e_y
    np.testing.assert_allclose(
        at(F.parse_flow("rotation:omega_rad_s=1,axis=x"), (0, 1, 0)), [[0, 0, 1]]
    )
    np.testing.assert_allclose(
        at(F.parse_flow("rotation:omega_rad_s=1,axis=y"), (0, 0, 1)), [[1, 0, 0]]
    )


def test_lamb_oseen_profile_peak_far_field_and_circulation():
    g, rc = 500.0, 1.0
    f = F.parse_flow(f"lamb-oseen:gamma_mm2_s={g},rc_mm={rc}")
    np.testing.assert_allclose(
        at(f, (rc, 0, 2)), [[0, g / (2 * math.pi * rc) * (1 - math.exp(-1)), 0]], rtol=1e-14
    )
    np.testing.assert_array_equal(at(f, (0, 0, 1)), [[0, 0, 0]])
    r = np.linspace(0.01, 5, 50001)
    ut = at(f, *np.column_stack([r, 0 * r, 0 * r]))[:, 1]
    k = int(np.argmax(ut))
    assert r[k] == pytest.approx(1.1209 * rc, abs=2e-4)  # the peak of the Lamb–Oseen profile
    assert ut[k] == pytest.approx(0.6382 * g / (2 * math.pi * rc), rel=1e-4)
    assert at(f, (100.0, 0, 0))[0, 1] == pytest.approx(g / (2 * math.pi * 100), rel=1e-12)
    # near the axis: solid-body rotation at Γ / (2π r_c²)
    assert at(f, (1e-6, 0, 0))[0, 1] == pytest.approx(g / (2 * math.pi * rc**2) * 1e-6, rel=1e-6)
    # circulation around a circle of radius r: Γ (1 − exp(−r²/r_c²))
    th = np.linspace(0, 2 * math.pi, 4001)[:-1]
    for rad in (0.5, 2.0):
        pts = np.column_stack([rad * np.cos(th), rad * np.sin(th), 0 * th])
        tangent = np.column_stack([-np.sin(th), np.cos(th), 0 * th])
        circ = np.sum(np.sum(f.velocity(pts) * tangent, axis=1)) * rad * (2 * math.pi / len(th))
        assert circ == pytest.approx(g * (1 - math.exp(-(rad**2) / rc**2)), rel=1e-12)


def test_vortices_are_axisymmetric_and_follow_their_axis_and_centre():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(50, 3))
    for name in ("lamb-oseen", "burgers", "hill", "rotation"):
        fz = F.parse_flow(f"{name}:axis=z")
        # a rotation of the points about z rotates the velocities
        a = 0.7
        rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        np.testing.assert_allclose(fz.velocity(p @ rot.T), fz.velocity(p) @ rot.T, atol=1e-12)
        # axis x is axis z with the coordinates cycled: (p, q, axis) = (x, y, z) -> (y, z, x)
        fx = F.parse_flow(f"{name}:axis=x")
        cyc = p[:, [2, 0, 1]]  # the point (p_x, p_y, p_z) of the z flow sits at (p_z, p_x, p_y)
        np.testing.assert_allclose(fx.velocity(cyc), fz.velocity(p)[:, [2, 0, 1]], atol=1e-12)
        # the centre translates the field
        fc = F.parse_flow(f"{name}:x0_mm=1,y0_mm=-2,z0_mm=0.5")
        np.testing.assert_allclose(fc.velocity(p + [1, -2, 0.5]), fz.velocity(p), atol=1e-12)


def test_burgers_strain_and_swirl():
    f = F.parse_flow("burgers:gamma_mm2_s=500,rc_mm=1,alpha_1_s=10")
    lo = F.parse_flow("lamb-oseen:gamma_mm2_s=500,rc_mm=1")
    p = np.array([[0.3, -0.4, 2.0], [2.0, 1.0, -1.0]])
    strain = np.column_stack([-5 * p[:, 0], -5 * p[:, 1], 10 * p[:, 2]])  # −α/2 r, α z
    np.testing.assert_allclose(f.velocity(p), lo.velocity(p) + strain, rtol=1e-14)


def test_hill_vortex_known_points_and_continuity():
    U, a = 50.0, 3.0
    f = F.parse_flow(f"hill:u_mm_s={U},a_mm={a}")
    np.testing.assert_allclose(at(f, (0, 0, 0)), [[0, 0, -1.5 * U]])
    np.testing.assert_allclose(at(f, (0, 0, a), (0, 0, -a)), np.zeros((2, 3)), atol=1e-12)
    np.testing.assert_allclose(at(f, (a, 0, 0), (0, -a, 0)), [[0, 0, 1.5 * U]] * 2, rtol=1e-12)
    np.testing.assert_allclose(at(f, (0, 0, 1e4 * a)), [[0, 0, U]], rtol=1e-10)
    # continuous across the sphere: just inside and just outside agree to O(eps)
    rng = np.random.default_rng(5)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    eps = 1e-9
    np.testing.assert_allclose(f.velocity(n * (a - eps)), f.velocity(n * (a + eps)), atol=1e-6)
    # reflection z -> -z: u_z even, the radial part odd
    p = rng.normal(size=(100, 3)) * 2
    m = p * [1, 1, -1]
    np.testing.assert_allclose(f.velocity(m), f.velocity(p) * [-1, -1, 1], atol=1e-12)
    # the sphere is a stream surface: no flow across it
    v = f.velocity(n * a)
    assert np.max(np.abs(np.sum(v * n, axis=1))) < 1e-12 * U


def test_abc_known_values_period_and_beltrami():
    A, B, C, lam = 1.0, 2.0, 3.0, 4.0
    f = F.parse_flow(f"abc:a_mm_s={A},b_mm_s={B},c_mm_s={C},wavelength_mm={lam}")
    np.testing.assert_allclose(at(f, (0, 0, 0)), [[C, A, B]], rtol=1e-15)
    np.testing.assert_allclose(at(f, (lam / 4, lam / 4, lam / 4)), [[A, B, C]], atol=1e-14)
    rng = np.random.default_rng(2)
    p = rng.random((100, 3)) * 10
    np.testing.assert_allclose(
        f.velocity(p + lam * np.array([1, -2, 3])), f.velocity(p), atol=1e-12
    )
    jac = _jacobian(f, p, 1e-5)  # curl u = k u
    curl = np.column_stack(
        [jac[:, 2, 1] - jac[:, 1, 2], jac[:, 0, 2] - jac[:, 2, 0], jac[:, 1, 0] - jac[:, 0, 1]]
    )
    np.testing.assert_allclose(curl, 2 * math.pi / lam * f.velocity(p), atol=1e-7)


def test_cylinder_without_drag_is_the_potential_flow():
    U, d = 50.0, 2.0
    f = F.parse_flow(f"cylinder:u_mm_s={U},d_mm={d},cd=0,axis=z,stream=y")
    R = d / 2
    # stagnation points front and rear, 2U at the sides, U far away; nothing along the axis
    np.testing.assert_allclose(at(f, (0, -R, 0), (0, R, 3)), np.zeros((2, 3)), atol=1e-12)
    np.testing.assert_allclose(at(f, (R, 0, 0), (-R, 0, -2)), [[0, 2 * U, 0]] * 2, rtol=1e-12)
    np.testing.assert_allclose(at(f, (0, 1e4, 0)), [[0, U, 0]], rtol=1e-7)
    # the surface is a streamline: tangential speed 2U sin(theta)
    th = np.linspace(0, 2 * math.pi, 73)
    pts = np.column_stack([R * np.sin(th), R * np.cos(th), 0 * th]) * (1 + 1e-12)
    v = f.velocity(pts)
    normal = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    assert np.max(np.abs(np.sum(v * normal, axis=1))) < 1e-9 * U
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 2 * U * np.abs(np.sin(th)), atol=1e-9 * U)


def test_cylinder_wake_solid_symmetry_flux_and_far_wake():
    U, d, cd, rew = 50.0, 2.0, 1.4, 20.0
    f = F.parse_flow(f"cylinder:u_mm_s={U},d_mm={d},cd={cd},re_wake={rew}")
    R, k, q = d / 2, rew / (2 * d), 0.5 * cd * U * d
    inside = np.array([[0.0, 0.0, 0.0], [0.5, -0.5, 3.0]])
    assert f.solid(inside).all() and not f.solid(np.array([[0.0, 1.01, 0.0]])).any()
    np.testing.assert_array_equal(f.velocity(inside), 0.0)
    rng = np.random.default_rng(4)
    p = rng.normal(size=(200, 3)) * 4
    p = p[~f.solid(p)]
    v = f.velocity(p)
    assert np.all(v[:, 2] == 0)  # 2-D: nothing along the cylinder's axis,
    np.testing.assert_array_equal(f.velocity(p * [1, 1, 0]), v)  # and the same at every z
    np.testing.assert_allclose(f.velocity(p * [-1, 1, 1]), v * [-1, 1, 1], atol=1e-12)  # mirror
    # no net source: the source feeds the wake's deficit, the flux out of any circle is 0
    th = np.linspace(0, 2 * math.pi, 20001)[:-1]
    for rad in (1.5 * R, 4 * R):
        pts = np.column_stack([rad * np.sin(th), rad * np.cos(th), 0 * th])
        out = np.sum(f.velocity(pts) * pts / rad, axis=1).mean() * 2 * math.pi * rad
        assert abs(out) < 1e-6 * U * rad
    # far downstream the wake is Oseen's laminar Gaussian: deficit Q sqrt(k / (2 pi s)),
    # half-width sqrt(s / k) (corrections O(1/(k s)) = 0.5 % here)
    s = 40.0
    n = np.linspace(-12, 12, 241)
    pts = np.column_stack([n, s + 0 * n, 0 * n])
    potential = F.parse_flow(f"cylinder:u_mm_s={U},d_mm={d},cd=0").velocity(pts)[:, 1]
    source = q / (2 * math.pi) * s / (s**2 + n**2)
    wake = f.velocity(pts)[:, 1] - potential - source
    gauss = -q * math.sqrt(k / (2 * math.pi * s)) * np.exp(-k * n**2 / (2 * s))
    np.testing.assert_allclose(wake, gauss, atol=0.01 * abs(gauss).max())
    # a mean-wake-like near field: slow fluid behind the cylinder, recovering downstream
    centre = f.velocity(np.array([[0, y, 0] for y in (1.2, 3.0, 6.0, 13.0)]))[:, 1] / U
    assert centre[0] < 0 < centre[1] < centre[2] < centre[3] < 1


# --------------------------------------------------------------------------------------------
# advection


def test_dormand_prince_tableau_is_scipys():
    from scipy.integrate import RK45

    dp = F.DORMAND_PRINCE
    for i in range(1, 6):
        np.testing.assert_allclose(dp["a"][i], RK45.A[i, :i], rtol=1e-15)
    np.testing.assert_allclose(dp["b"][:6], RK45.B, rtol=1e-15)
    np.testing.assert_allclose(dp["e"], -RK45.E, rtol=1e-12, atol=1e-17)  # scipy: b* − b
    np.testing.assert_allclose(dp["c"][:6], RK45.C, rtol=1e-15)


TOL = 1e-5  # mm: 1e-4 voxel of 0.1 mm (lfsim.fields.pairs.TOL_VOXEL)


def test_uniform_motion_is_exact():
    f = F.parse_flow("uniform:u_mm_s=50,v_mm_s=-20,w_mm_s=5")
    p = np.random.default_rng(0).random((100, 3))
    q, stats = F.advect(f.velocity, p, 0.01, TOL)
    np.testing.assert_allclose(q, p + 0.01 * np.array([50, -20, 5]), atol=1e-14)
    assert stats["steps"] == 1


@pytest.mark.parametrize("angle", [0.2, 3.0, 12.0])
def test_solid_body_rotation_meets_the_error_bound(angle):
    """Closed form: a rotation by Ω dt. Large angles take many steps; the error stays ≤ TOL."""
    omega, dt = 10.0, angle / 10.0
    f = F.parse_flow(f"rotation:omega_rad_s={omega},axis=y,x0_mm=0.5")
    p = (np.random.default_rng(1).random((300, 3)) - 0.5) * [14.1, 7.1, 14.1]
    q, stats = F.advect(f.velocity, p, dt, TOL)
    c, s = math.cos(omega * dt), math.sin(omega * dt)
    r = p - [0.5, 0, 0]  # about y: (z, x) rotate
    exact = np.column_stack([r[:, 0] * c + r[:, 2] * s, r[:, 1], r[:, 2] * c - r[:, 0] * s]) + [
        0.5,
        0,
        0,
    ]
    err = np.linalg.norm(q - exact, axis=1)
    assert err.max() <= TOL
    if angle > 1:
        assert stats["steps"] > 3 and stats["rejected"] >= 0


def test_lamb_oseen_circles_meet_the_error_bound_and_a_loose_tolerance_does_not():
    """Closed form: circles at the angular speed u_θ(r)/r, fastest near the core (differential
    rotation: a looser tolerance gives a larger error, so the bound is what holds it)."""
    f = F.parse_flow("lamb-oseen:gamma_mm2_s=500,rc_mm=1")
    rng = np.random.default_rng(2)
    p = (rng.random((300, 3)) - 0.5) * [6, 6, 2]
    dt = 0.2  # 2.5 turns near the axis (Γ / (2π r_c²) = 80 rad/s), less outside
    r2 = p[:, 0] ** 2 + p[:, 1] ** 2
    w = 500 / (2 * math.pi * r2) * (1 - np.exp(-r2))
    ang = w * dt
    exact = np.column_stack(
        [
            p[:, 0] * np.cos(ang) - p[:, 1] * np.sin(ang),
            p[:, 0] * np.sin(ang) + p[:, 1] * np.cos(ang),
            p[:, 2],
        ]
    )
    q, _ = F.advect(f.velocity, p, dt, TOL)
    assert np.linalg.norm(q - exact, axis=1).max() <= TOL
    loose, _ = F.advect(f.velocity, p, dt, 1e3 * TOL)
    assert np.linalg.norm(loose - exact, axis=1).max() > 10 * TOL


def test_advect_stops_points_entering_a_solid_and_refuses_bad_arguments():
    f = F.parse_flow("cylinder:cd=1.4,re_wake=20")
    # points on the rear centreline, where the wake flows back into the cylinder
    p = np.array([[0.0, 1.05, 0.0], [0.0, 1.1, 0.0], [3.0, 5.0, 0.0]])
    q, stats = F.advect(f.velocity, p, 0.05, TOL, stop=f.solid)
    assert stats["stopped"] >= 1 and f.solid(q)[:2].any() and not f.solid(q)[2]
    with pytest.raises(ValueError, match="dt_s"):
        F.advect(f.velocity, p, 0.0, TOL)
    with pytest.raises(ValueError, match="tol_mm"):
        F.advect(f.velocity, p, 1.0, float("nan"))
    with pytest.raises(F.AdvectionError, match="more than 3 steps"):
        F.advect(F.parse_flow("rotation").velocity, p, 10.0, TOL, max_steps=3)
