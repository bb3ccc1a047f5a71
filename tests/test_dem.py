"""DEM solver physics tests: Hertz impact (SPEC.md section 6), restitution, Coulomb sliding,
contact history across neighbour rebuilds, slopes, periodic wrap, input validation."""

import math

import numpy as np
import pytest
import warp as wp

from warp_lbmdem.dem import (
    DEMSolver,
    Material,
    ParticleModel,
    Wall,
    effective_moduli,
    rayleigh_time_step,
)
from warp_lbmdem.errors import SceneError, StabilityError
from warp_lbmdem.validation.cases_dem import hertz_theory, hertz_wall_impact, oblique_impact, restitution_wall, run_impact

wp.config.quiet = True
NO_G = (0.0, 0.0, 0.0)


def test_hertz_sphere_on_plane_elastic(device):
    r = hertz_wall_impact(v=0.5, device=device)
    assert r["force"] == pytest.approx(r["force_ref"], rel=0.01)
    assert r["overlap"] == pytest.approx(r["overlap_ref"], rel=0.01)
    assert r["duration"] == pytest.approx(r["duration_ref"], rel=0.01)
    assert r["rebound_ratio"] == pytest.approx(1.0, abs=0.005)  # energy recovered within 0.5 %
    assert r["energy_ratio"] == pytest.approx(1.0, abs=0.005)


def test_hertz_two_spheres_elastic(device):
    mat = Material(E=5e7, nu=0.25, e=1.0, mu=0.3)
    r1, r2, v = 1.0e-3, 0.7e-3, 0.8
    model = ParticleModel([r1, r2], mat, gravity=NO_G, device=device)
    m1, m2 = (float(x) for x in model.mass_np)
    e_star, _ = effective_moduli(mat, mat)
    d_th, f_th, t_th = hertz_theory(m1 * m2 / (m1 + m2), r1 * r2 / (r1 + r2), e_star, v)
    # relative speed v, zero total momentum
    v1, v2 = v * m2 / (m1 + m2), -v * m1 / (m1 + m2)
    x2 = r1 + r2 + 0.2 * d_th
    state = model.state([[0, 0, 0], [x2, 0, 0]], velocities=[[v1, 0, 0], [v2, 0, 0]])
    solver = DEMSolver(model, dt=t_th / 200, v_max=v)
    f, d, t = run_impact(model, state, solver, lambda x: r1 + r2 - (x[1, 0] - x[0, 0]), 4000)
    assert f == pytest.approx(f_th, rel=0.01)
    assert d == pytest.approx(d_th, rel=0.01)
    assert t == pytest.approx(t_th, rel=0.01)
    ke0 = 0.5 * (m1 * v1**2 + m2 * v2**2)
    assert state.kinetic_energy() / ke0 == pytest.approx(1.0, abs=0.005)
    f_pair = state.force.numpy()
    assert np.allclose(f_pair[0], -f_pair[1])


@pytest.mark.parametrize("e", [0.1, 0.3, 0.5, 0.9])
def test_restitution(e, device):
    assert restitution_wall(e, v=0.5, device=device)["ratio"] == pytest.approx(e, rel=0.02)


def test_restitution_pair(device):
    mat = Material(E=1e7, nu=0.3, mu=0.5, e=0.3)
    r, v = 1e-3, 0.4
    model = ParticleModel([r, r], mat, gravity=NO_G, device=device)
    m = float(model.mass_np[0])
    d_th, _, t_th = hertz_theory(m / 2, r / 2, effective_moduli(mat, mat)[0], v)
    state = model.state([[0, 0, 0], [2 * r + 0.2 * d_th, 0, 0]], velocities=[[v / 2, 0, 0], [-v / 2, 0, 0]])
    solver = DEMSolver(model, dt=t_th / 200, v_max=v)
    run_impact(model, state, solver, lambda x: 2 * r - (x[1, 0] - x[0, 0]), 4000)
    vel = state.velocity.numpy()
    assert (vel[1, 0] - vel[0, 0]) / v == pytest.approx(0.3, rel=0.02)


def test_oblique_impact_gross_sliding(device):
    r = oblique_impact(mu=0.3, e=0.5, vn=0.5, vt=2.0, device=device)
    assert r["vn_ratio"] == pytest.approx(0.5, rel=0.02)
    assert r["dvt"] == pytest.approx(r["dvt_ref"], rel=0.02)
    assert r["dvt"] == pytest.approx(r["dvt_ref_measured_e"], rel=0.005)  # Coulomb impulse with the measured e
    # friction at the contact point (below the centre) spins the sphere about -y... +y for +x sliding:
    # torque = (-r z) x (-F_t x) = r F_t (z x x) = r F_t y
    assert r["omega"] == pytest.approx(r["omega_ref"], rel=0.01)
    assert r["omega_off_axis"] < 1e-3
    # the contact point still slides forward at the end (gross sliding held throughout)
    assert r["slip"] > 0.0


def _pair_oblique(skin, rebuild_every_step=False, wipe_history=False, *, device):
    """Two spheres, oblique impact in the sticking regime (history-dominated)."""
    mat = Material(E=1e7, nu=0.3, mu=0.9, e=0.95)
    r, vn, vt = 1e-3, 0.5, 0.05
    model = ParticleModel([r, r], mat, gravity=NO_G, skin=skin, device=device)
    m = float(model.mass_np[0])
    d_th, _, t_th = hertz_theory(m / 2, r / 2, effective_moduli(mat, mat)[0], vn)
    state = model.state([[0, 0, 0], [2 * r + 0.2 * d_th, 0, 0]],
                        velocities=[[vn / 2, vt / 2, 0], [-vn / 2, -vt / 2, 0]])
    solver = DEMSolver(model, dt=t_th / 200, v_max=vn)
    solver.rebuild_every_step = rebuild_every_step
    xi_max = 0.0
    in_contact_builds = []
    for _ in range(600):
        if wipe_history:
            state.contacts.xi.zero_()
        b0 = state.contacts.builds
        solver.step(state)
        x = state.position.numpy()
        if np.linalg.norm(x[1] - x[0]) < 2 * r:
            in_contact_builds.append(state.contacts.builds - b0)
            xi_max = max(xi_max, float(np.abs(state.contacts.xi.numpy()).max()))
    return state, xi_max, sum(in_contact_builds), len(in_contact_builds)


def test_contact_history_survives_rebuild(device):
    ref, xi_ref, builds_ref, n_c = _pair_oblique(skin=1e-3, device=device)
    reb, xi_reb, builds_reb, _ = _pair_oblique(skin=0.0, rebuild_every_step=True, device=device)
    wiped, _, _, _ = _pair_oblique(skin=1e-3, wipe_history=True, device=device)
    assert builds_ref == 0 and builds_reb == n_c > 50  # one rebuild per contact step
    assert xi_ref > 0.0 and xi_reb == pytest.approx(xi_ref, rel=1e-5)
    for name in ("velocity", "angular_velocity"):
        a, b = getattr(ref, name).numpy(), getattr(reb, name).numpy()
        assert np.allclose(a, b, rtol=1e-5, atol=1e-6 * np.abs(a).max())
    # the history matters here: without it the tangential rebound is very different
    vy_ref = ref.velocity.numpy()[0, 1]
    vy_wiped = wiped.velocity.numpy()[0, 1]
    assert abs(vy_wiped - vy_ref) > 0.2 * abs(0.025 - vy_ref)
    # history is dropped once the pair has separated
    assert np.all(ref.contacts.xi.numpy() == 0.0)


def _slope(theta_deg, mu, mu_r, duration, r=0.01, *, device):
    th = math.radians(theta_deg)
    mat = Material(E=1e7, nu=0.3, mu=mu, e=0.3, mu_r=mu_r)
    g = 9.81
    n = (math.sin(th), 0.0, math.cos(th))  # plane through the origin, tilted about y; downhill = -x'
    model = ParticleModel([r], mat, walls=[Wall((0, 0, 0), n)], gravity=(0, 0, -g), device=device)
    m = float(model.mass_np[0])
    e_star = model._wall_moduli[0][0]
    d_static = (m * g * math.cos(th) / (4 / 3 * e_star * math.sqrt(r))) ** (2 / 3)
    state = model.state([np.array(n) * (r - d_static)])
    solver = DEMSolver(model)
    steps = int(duration / solver.dt)
    down = np.array([math.cos(th), 0.0, -math.sin(th)])  # unit vector down the slope
    s = []
    for _ in range(steps):
        solver.step(state)
        s.append(float(state.position.numpy()[0] @ down))
    return np.array(s), solver.dt, th, model


def _accel(s, dt):
    t = dt * np.arange(1, len(s) + 1)
    return np.polyfit(t[len(t) // 4:], s[len(s) // 4:], 2)[0] * 2


def test_slope_at_rest_below_friction_and_rolling_angle(device):
    # tan(10 deg) = 0.18 < mu = 0.5 and < mu_r = 0.3: neither slides nor rolls
    s, dt, th, _ = _slope(10.0, mu=0.5, mu_r=0.3, duration=0.2, device=device)
    k = len(s) // 2
    assert abs(s[-1] - s[k]) < 1e-5 * 0.01  # no creep after settling
    assert abs(s[-1]) < 1e-3 * 0.01
    # the same slope without rolling resistance rolls away (the test can fail)
    s2, dt2, _, _ = _slope(10.0, mu=0.5, mu_r=0.0, duration=0.05, device=device)
    assert s2[-1] > 100 * abs(s[-1])


def test_slope_rolls_against_rolling_resistance(device):
    # tan(20 deg) = 0.36 > mu_r = 0.1: rolls without slip, a = g (sin - mu_r cos) / (1 + 2/5)
    s, dt, th, _ = _slope(20.0, mu=0.5, mu_r=0.1, duration=0.1, device=device)
    assert _accel(s, dt) == pytest.approx(9.81 * (math.sin(th) - 0.1 * math.cos(th)) / 1.4, rel=0.03)


def test_slope_rolls_without_slipping(device):
    # tan(20 deg) < 7/2 mu: rolls, a = 5/7 g sin(theta)
    s, dt, th, _ = _slope(20.0, mu=0.5, mu_r=0.0, duration=0.1, device=device)
    assert _accel(s, dt) == pytest.approx(5.0 / 7.0 * 9.81 * math.sin(th), rel=0.03)


def test_slope_slides_above_friction_angle(device):
    mu = 0.2
    # tan(40 deg) = 0.84 > 7/2 mu = 0.7: slides while spinning up, a = g (sin - mu cos)
    s, dt, th, _ = _slope(40.0, mu=mu, mu_r=0.0, duration=0.1, device=device)
    assert _accel(s, dt) == pytest.approx(9.81 * (math.sin(th) - mu * math.cos(th)), rel=0.03)


def _pair_forces(x0, x1, periodic, box=(0.0, 0.01), *, device):
    mat = Material(E=1e7, nu=0.3, mu=0.5, e=0.5)
    r = 1e-3
    lo, hi = box
    model = ParticleModel([r, r], mat, gravity=NO_G, periodic=periodic, box_lo=(lo,) * 3, box_hi=(hi,) * 3,
                          device=device)
    st = model.state([x0, x1], velocities=[[0.1, 0.05, 0.0], [-0.1, 0.0, 0.02]],
                     angular_velocities=[[0, 0, 10.0], [5.0, 0, 0]])
    solver = DEMSolver(model)
    out = []
    for _ in range(20):
        solver.step(st)
        out.append(st.force.numpy().copy())
    return np.array(out), st


def test_periodic_wrap_contact_equals_interior(device):
    d = 2e-3 - 2e-5  # small overlap
    inner, _ = _pair_forces([0.005 - d / 2, 0.005, 0.005], [0.005 + d / 2, 0.005, 0.005], (False, False, False),
                            device=device)
    # same pair straddling the x = 0 / x = L boundary
    wrapped, st = _pair_forces([0.01 - d / 2, 0.005, 0.005], [d / 2, 0.005, 0.005], (True, False, False), device=device)
    assert np.abs(inner).max() > 0
    assert np.allclose(wrapped, inner, rtol=2e-3, atol=2e-3 * np.abs(inner).max())
    x = st.position.numpy()
    assert np.all((x[:, 0] >= 0.0) & (x[:, 0] < 0.01))


def test_two_simulations_in_one_process_are_independent(device):
    d = 2e-3 - 2e-5
    a, _ = _pair_forces([0.005 - d / 2, 0.005, 0.005], [0.005 + d / 2, 0.005, 0.005], (False, False, False),
                        device=device)
    mat = Material(E=1e7, nu=0.3, mu=0.5, e=0.5)
    m1 = ParticleModel([1e-3, 1e-3], mat, gravity=NO_G, device=device)
    m2 = ParticleModel([1e-3], Material(E=1e8), walls=[Wall()], gravity=(0, 0, -9.81), device=device)
    s1 = m1.state([[0.005 - d / 2, 0.005, 0.005], [0.005 + d / 2, 0.005, 0.005]],
                  velocities=[[0.1, 0.05, 0.0], [-0.1, 0.0, 0.02]], angular_velocities=[[0, 0, 10.0], [5.0, 0, 0]])
    s2 = m2.state([[0, 0, 0.002]])
    sol1, sol2 = DEMSolver(m1), DEMSolver(m2)
    for k in range(20):
        sol1.step(s1)
        sol2.step(s2)
        assert np.allclose(s1.force.numpy(), a[k])


def test_neighbour_list_rebuilds_only_after_half_skin(device):
    mat = Material(E=1e7, nu=0.3, e=0.5)
    r, skin, v = 1e-3, 2e-4, 0.2
    model = ParticleModel([r, r], mat, gravity=NO_G, skin=skin, device=device)
    st = model.state([[0, 0, 0], [0.01, 0, 0]], velocities=[[v, 0, 0], [0, 0, 0]])
    solver = DEMSolver(model)
    steps = 200
    assert st.contacts.builds == 1  # built once by model.state (overlap check)
    solver.run(st, steps)
    # the check before step k sees a displacement v k dt; rebuild when > skin/2 since the last build
    expected, last = 1, 0.0
    for k in range(steps):
        if v * k * solver.dt - last > skin / 2:
            expected += 1
            last = v * k * solver.dt
    assert expected > 4
    assert st.contacts.builds == expected


def test_neighbour_overflow_grows_with_warning(device):
    mat = Material(E=1e7, nu=0.3, e=0.5)
    r = 1e-3
    model = ParticleModel([r] * 4, mat, gravity=NO_G, max_neighbours=1, device=device)
    x = [[0, 0, 0], [2 * r, 0, 0], [0, 2 * r, 0], [0, 0, 2 * r]]
    with pytest.warns(RuntimeWarning, match="overflow"):
        st = model.state(x)
    assert st.contacts.capacity >= 3
    i, j, _ = st.contacts.pairs()
    assert len(i) == 3 and set(j[i == 0]) == {1, 2, 3}


def test_time_step_formulas_and_limit(device):
    mat = Material()  # Table 2 sand
    r = 0.25e-3
    G = mat.E / (2 * (1 + mat.nu))
    dt_r = math.pi * r * math.sqrt(2650.0 / G) / (0.1631 * 0.4 + 0.8766)
    assert rayleigh_time_step(r, mat) == pytest.approx(dt_r, rel=1e-12)
    model = ParticleModel([r, 2 * r], mat, walls=[Wall()], device=device)
    m = 2650.0 * 4 / 3 * math.pi * r**3
    e_pair = mat.E / (2 * (1 - mat.nu**2))
    tc_pair = 2.87 * ((m / 2) ** 2 / (r / 2 * e_pair**2 * 1.0)) ** 0.2
    tc_wall = 2.87 * (m**2 / (r * e_pair**2 * 1.0)) ** 0.2
    assert model.hertz_contact_time(1.0) == pytest.approx(min(tc_pair, tc_wall), rel=1e-9)
    limit = model.critical_time_step(1.0)
    assert limit == pytest.approx(0.2 * min(dt_r, tc_pair, tc_wall), rel=1e-9)
    DEMSolver(model, dt=limit)
    with pytest.raises(StabilityError, match="Rayleigh") as err:
        DEMSolver(model, dt=1.5 * limit)
    assert f"{dt_r:.4g}" in str(err.value) and f"{min(tc_pair, tc_wall):.4g}" in str(err.value)


def test_nan_position_is_stability_error(device):
    model = ParticleModel([1e-3], Material(E=1e7), gravity=NO_G, device=device)
    st = model.state([[0, 0, 0]])
    solver = DEMSolver(model)
    solver.step(st)
    st.position.assign(np.array([[np.nan, 0, 0]], np.float32))
    with pytest.raises(StabilityError) as err:
        solver.step(st)
    assert err.value.particle == 0


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(E=-1.0), "material.E"),
        (dict(e=0.0), "material.e"),
        (dict(e=1.2), "material.e"),
        (dict(nu=0.5), "material.nu"),
        (dict(nu=-1.0), "material.nu"),
        (dict(mu=-0.1), "material.mu"),
        (dict(density=0.0), "material.density"),
    ],
)
def test_bad_material_raises(kwargs, key):
    with pytest.raises(SceneError, match=key.replace(".", r"\.")):
        Material(**kwargs)


def test_bad_scene_inputs_raise(device):
    with pytest.raises(SceneError, match="radius"):
        ParticleModel([1e-3, -1e-3], device=device)
    with pytest.raises(SceneError, match="radius"):
        ParticleModel([1e-3, 0.0], device=device)
    model = ParticleModel([1e-3, 1e-3], Material(E=1e7), walls=[Wall()], device=device)
    with pytest.raises(SceneError, match="overlap"):
        model.state([[0, 0, 0.01], [1.5e-3, 0, 0.01]])  # 25 % overlap
    model.state([[0, 0, 0.01], [1.99e-3, 0, 0.01]])  # 0.5 %: within tolerance
    with pytest.raises(SceneError, match="wall 0"):
        model.state([[0, 0, 0.0], [0, 0, 0.01]])
    with pytest.raises(SceneError, match="periodic"):
        ParticleModel([1e-3], periodic=(True, False, False), box_lo=(0, 0, 0), box_hi=(0.004, 1, 1), device=device)
    with pytest.raises(SceneError, match="normal"):
        Wall(normal=(0, 0, 0))


def test_virtual_mass_update(device):
    """(m + m_v) Δv = (F + m_v a_prev) Δt: a constant force accelerates a grain at F/(m + m_v) from
    rest (a_prev = 0) and at F/m once a_prev = F/m (the steady limit, where the virtual-mass terms
    cancel); torque likewise with I_v = (m_v/m) I. Bad virtual masses are rejected."""
    mat = Material(E=1e7, nu=0.3, e=0.5, mu=0.3, density=2650.0)
    model = ParticleModel([1e-3], mat, gravity=NO_G, device=device)
    m, inertia = float(model.mass_np[0]), float(model.inertia_np[0])
    mv = 1.5 * m
    model.set_virtual_mass([mv])
    st = model.state([[0.0, 0.0, 0.0]])
    f, t = np.array([1e-5, 0.0, -2e-5]), np.array([0.0, 3e-12, 0.0])
    st.external_force.assign(wp.array([f], dtype=wp.vec3, device=device))
    st.external_torque.assign(wp.array([t], dtype=wp.vec3, device=device))
    solver = DEMSolver(model, dt=1e-6)
    solver.step(st)
    v1, w1 = st.velocity.numpy()[0].astype(float), st.angular_velocity.numpy()[0].astype(float)
    assert v1 == pytest.approx(f * 1e-6 / (m + mv), rel=1e-4)
    assert w1 == pytest.approx(t * 1e-6 / (inertia + 1.5 * inertia), rel=1e-4, abs=1e-30)
    st.virtual_accel.assign(wp.array([f / m], dtype=wp.vec3, device=device))
    st.virtual_alpha.assign(wp.array([t / inertia], dtype=wp.vec3, device=device))
    solver.step(st)
    v2, w2 = st.velocity.numpy()[0].astype(float), st.angular_velocity.numpy()[0].astype(float)
    assert v2 - v1 == pytest.approx(f * 1e-6 / m, rel=1e-4)
    assert w2 - w1 == pytest.approx(t * 1e-6 / inertia, rel=1e-4, abs=1e-30)
    for bad in ([-1.0], [1.0, 2.0], [float("nan")]):
        with pytest.raises(SceneError, match="virtual mass"):
            model.set_virtual_mass(bad)


# -- walls: rigid by a flag, e and mu from the grain unless given (issue 46, item 4) -----------------

def test_rigid_wall_rebounds_with_the_grain_restitution(device):
    from warp_lbmdem.validation.cases_dem import wall_impact
    mat = Material(E=1e7, nu=0.3, mu=0.2, e=0.7)
    model, state, _, _ = wall_impact(mat, v=0.5, wall_kw={"rigid": True}, device=device)
    # rigid: E* = E / (1 - nu^2), twice the same-material wall's; e and mu are the grain's
    assert model._wall_moduli[0][0] == pytest.approx(mat.E / (1 - mat.nu**2), rel=1e-12)
    assert model.wall_params.numpy()[0]["mu"] == pytest.approx(0.2)
    assert float(state.velocity.numpy()[0, 2]) / 0.5 == pytest.approx(0.7, rel=0.02)


def test_rigid_wall_with_explicit_e_and_mu_uses_them(device):
    from warp_lbmdem.validation.cases_dem import wall_impact
    mat = Material(E=1e7, nu=0.3, mu=0.2, e=0.7)
    model, state, _, _ = wall_impact(mat, v=0.5, wall_kw={"rigid": True, "e": 0.4, "mu": 0.6}, device=device)
    assert model.wall_params.numpy()[0]["mu"] == pytest.approx(0.6)
    assert float(state.velocity.numpy()[0, 2]) / 0.5 == pytest.approx(0.4, rel=0.02)
    # and an explicit e/mu on a Material(E=inf) wall: no warning, the given values
    grain = Material(E=1e7, nu=0.3, mu=0.2, e=0.7)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = ParticleModel([1e-3], grain, walls=[Wall(material=Material(E=math.inf), e=0.7, mu=0.2)], device=device)
    assert m._wall_moduli[0][0] == pytest.approx(grain.E / (1 - grain.nu**2), rel=1e-12)


def test_rigid_material_wall_taking_material_defaults_warns(device):
    grain = Material(E=1e7, nu=0.3, mu=0.2, e=0.7)
    with pytest.warns(RuntimeWarning, match=r"e = 0.3 \(the grain's 0.7\) and mu = 0.5 \(the grain's 0.2\).*rigid=True"):
        m = ParticleModel([1e-3], grain, walls=[Wall(material=Material(E=math.inf))], device=device)
    assert m.wall_params.numpy()[0]["mu"] == pytest.approx(0.5)  # what was asked for, but said aloud
    with pytest.raises(SceneError, match="wall.rigid"):
        Wall(rigid=True, material=Material(E=1e8))
    with pytest.raises(SceneError, match="wall.e"):
        Wall(rigid=True, e=0.0)
    # the default wall stays the grain's own material (the packings and scenes use it)
    soft = ParticleModel([1e-3], grain, walls=[Wall()], device=device)
    assert soft._wall_moduli[0][0] == pytest.approx(grain.E / (2 * (1 - grain.nu**2)), rel=1e-12)


def test_dem_solver_default_v_max_from_box_and_state(device):
    from warp_lbmdem.dem import default_v_max
    mat = Material(E=1e7, nu=0.3)
    free = ParticleModel([1e-3], mat, device=device)
    assert DEMSolver(free).v_max == 1.0  # no box, no state: the floor (the earlier fixed default)
    tall = ParticleModel([1e-3], mat, box_lo=(0, 0, 0), box_hi=(0.01, 0.01, 0.2), device=device)
    assert DEMSolver(tall).v_max == pytest.approx(math.sqrt(2 * 9.81 * 0.2))  # free fall over the box
    st = tall.state([[0.005, 0.005, 0.1]], velocities=[[0, 0, -3.0]])
    sol = DEMSolver(tall, state=st)
    assert sol.v_max == pytest.approx(4.5) == default_v_max(tall, st)
    assert sol.dt == pytest.approx(tall.critical_time_step(4.5))
    assert DEMSolver(tall, v_max=0.3, state=st).v_max == 0.3  # given: kept
