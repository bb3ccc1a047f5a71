"""Sharp solid boundaries of frozen grains: solid nodes, cut-link wall distances, interpolated
bounce-back (CLI, Bouzidi linear/quadratic) against the half-way rule, mass, τ-independence and
Zick & Homsy."""

import math

import numpy as np
import pytest

from warp_lbmdem.validation.flows import channel_sharp_error, sc_array_sharp
from warp_lbmdem.kernels.lattice import E, Q
from warp_lbmdem.lbm import FluidModel, FluidSolver
from warp_lbmdem.solid_links import SolidLinks, link_tables, parabolic_coefficients, sphere_links

ZH = {0.125: 4.292, 0.216: 7.442, 0.343: 15.4}  # Zick & Homsy 1982, warp_lbmdem/data/zick_homsy_sc.csv


def _brute_links(shape, periodic, centres, radii):
    """Solid nodes and first entries of every cut link, by numpy (the reference)."""
    nx, ny, nz = shape
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    nodes = np.stack([x, y, z], axis=-1).reshape(-1, 3) + 0.5
    solid = np.zeros(nodes.shape[0], dtype=bool)
    for c, r in zip(centres, radii):
        d = nodes - c
        if periodic[0]:
            d[:, 0] -= nx * np.round(d[:, 0] / nx)
        if periodic[1]:
            d[:, 1] -= ny * np.round(d[:, 1] / ny)
        if periodic[2]:
            d[:, 2] -= nz * np.round(d[:, 2] / nz)
        solid |= np.einsum("ij,ij->i", d, d) < r * r
    out = {}
    idx = np.arange(nodes.shape[0])
    for q in range(1, Q):
        e = np.array(E[q])
        src = np.stack([x, y, z], axis=-1).reshape(-1, 3) - e
        ok = np.ones(len(src), dtype=bool)
        for a, n in enumerate(shape):
            if periodic[a]:
                src[:, a] %= n
            else:
                ok &= (src[:, a] >= 0) & (src[:, a] < n)
        s_idx = (np.clip(src[:, 2], 0, nz - 1) * ny + np.clip(src[:, 1], 0, ny - 1)) * nx + np.clip(src[:, 0], 0, nx - 1)
        cut = ok & ~solid & solid[s_idx]
        for cell in idx[cut]:
            best = 2.0
            p0 = nodes[cell]
            for c, r in zip(centres, radii):
                d0 = p0 - c
                for a, n in enumerate(shape):
                    if periodic[a]:
                        d0[a] -= n * np.round(d0[a] / n)
                dd = -e.astype(float)
                A, B, C = dd @ dd, 2 * d0 @ dd, d0 @ d0 - r * r
                disc = B * B - 4 * A * C
                if disc >= 0:
                    t = (-B - math.sqrt(disc)) / (2 * A)
                    if 0 <= t <= 1:
                        best = min(best, t)
            out[(int(cell), q)] = best
    return solid.reshape(nz, ny, nx), out


@pytest.mark.parametrize("periodic", [(True, True, True), (True, True, False)])
def test_wall_distances_match_the_spheres(periodic, device):
    shape = (12, 11, 13)
    centres = np.array([[5.3, 5.1, 6.2], [0.7, 9.4, 4.0], [8.9, 3.0, 8.8]])  # one wraps across x and y
    radii = np.array([3.1, 2.4, 2.6])  # the first and third overlap near (7.5, 4, 7.5)
    links = sphere_links(shape, periodic, centres, radii, device=device)
    solid, ref = _brute_links(shape, periodic, centres, radii)
    assert np.array_equal(links.solid, solid)
    got = {(int(c), int(q)): float(w) for c, q, w in zip(links.link_cell, links.link_dir, links.q_wall)}
    assert set(got) == set(ref)
    worst = max(abs(got[k] - ref[k]) for k in ref)
    assert worst < 2e-5, worst  # float32 on the device, float64 here
    assert 0.0 < links.q_wall.min() and links.q_wall.max() <= 1.0
    # the order the step meets them: lattice order of the cell, then ascending q
    key = links.link_cell * Q + links.link_dir
    assert np.all(np.diff(key) > 0)


def _one_sphere(n=10, a=3.3, *, device):
    return sphere_links((n, n, n), (True, True, True), [[n / 2, n / 2 + 0.2, n / 2 - 0.3]], [a], device=device)


@pytest.mark.parametrize("scheme", ["linear", "quadratic", "cli"])
def test_link_rules_sum_to_one_and_reduce_to_half_way(scheme, device):
    links = _one_sphere(device=device)
    base, coef, src, rules = link_tables(links, (10, 10, 10), (True,) * 3, scheme)
    assert np.allclose(coef.sum(axis=1), 1.0, atol=1e-6)
    assert sum(rules.values()) == links.count
    half = SolidLinks(links.solid, links.link_mask, links.link_cell, links.link_dir,
                      np.full_like(links.q_wall, 0.5))
    _, coef_h, _, _ = link_tables(half, (10, 10, 10), (True,) * 3, scheme)
    assert np.allclose(coef_h, [1.0, 0.0, 0.0], atol=1e-7)
    # the first link of every cell with links, in the cell order
    counts = np.bincount(links.link_cell, minlength=1000)
    assert np.array_equal(base[counts > 0], np.flatnonzero(np.r_[1, np.diff(links.link_cell)]))


def _step_pair(links, interpolation, storage="lattice", steps=40, precision="fp32", *, device):
    n = links.solid.shape[0]
    m = FluidModel(shape=(n, n, n), tau=0.7, precision=precision, body_force=(2e-6, 1e-6, 0.0), storage=storage,
                   device=device)
    m.set_solid_links(links, interpolation)
    s = FluidSolver(m)
    rng = np.random.default_rng(3)
    a = m.state(rho=1.0 + rng.uniform(-0.01, 0.01, (n, n, n)), u=rng.uniform(-0.01, 0.01, (n, n, n, 3)))
    out = s.run(a, m.state(), steps)
    s.close()
    return m, s, out


@pytest.mark.parametrize("scheme", ["linear", "cli", "quadratic"])
def test_interpolation_at_half_way_is_the_bounce_back_bit_for_bit(scheme, device):
    links = _one_sphere(device=device)
    half = SolidLinks(links.solid, links.link_mask, links.link_cell, links.link_dir,
                      np.full_like(links.q_wall, 0.5))
    _, _, a = _step_pair(half, scheme, device=device)
    _, _, b = _step_pair(half, "none", device=device)
    assert np.array_equal(a.f.numpy(), b.f.numpy())


def test_parabolic_rule_sums_to_one_and_falls_back(device):
    links = _one_sphere(device=device)
    base, coef, src, rules = link_tables(links, (10, 10, 10), (True,) * 3, "parabolic", lambda_minus=0.375)
    assert coef.shape == (links.count, 6)
    assert np.allclose(coef[:, :5].sum(axis=1), 1.0, atol=1e-6)
    assert sum(rules.values()) == links.count and rules["parabolic"] > 0.8 * links.count
    c = parabolic_coefficients(np.array([0.0, 0.5, 1.0]), 0.375)
    assert np.allclose(c[:, :5].sum(axis=1), 1.0) and np.all(c[:, 0] == 1.0)
    with pytest.raises(Exception, match="Λ⁻"):
        link_tables(links, (10, 10, 10), (True,) * 3, "parabolic")


@pytest.mark.parametrize("tau,lam", [(0.8, 3.0 / 16.0), (2.0, 3.0 / 16.0), (1.0, 1.0 / 12.0), (0.6, 0.25)])
def test_parabolic_rule_is_exact_for_poiseuille_at_any_wall_distance(tau, lam):
    """Walls 0.3 and 0.2 of a link from the nodes, force-driven: the parabolic rule gives the exact
    parabola at every node for every τ and Λ (measured 1e-8: the steady tolerance), the CLI is 3–5 % off."""
    assert channel_sharp_error("parabolic", tau, lam) < 1e-6
    assert channel_sharp_error("cli", tau, lam) > 1e-2


@pytest.mark.parametrize("scheme", ["cli", "linear", "parabolic"])
def test_fluid_storage_matches_lattice_storage(scheme, device):
    links = _one_sphere(device=device)
    _, _, a = _step_pair(links, scheme, storage="lattice", device=device)
    _, _, b = _step_pair(links, scheme, storage="fluid", device=device)
    fluid = ~links.solid.reshape(-1)  # (the solid cells hold no populations in the fluid storage)
    assert np.array_equal(a.f_lattice()[:, fluid], b.f_lattice()[:, fluid])


@pytest.mark.parametrize("scheme", ["cli", "linear", "quadratic", "parabolic"])
def test_interpolated_links_conserve_mass(scheme, device):
    """Each step hands a link's unreturned mass to the cell's rest population: a periodic box with a
    sphere keeps its mass to round-off (without the fix the linear rule loses ~1e-9 a step)."""
    links = _one_sphere(device=device)
    m, s, out = _step_pair(links, scheme, steps=400, precision="fp64", device=device)
    n = links.solid.shape[0]
    rng = np.random.default_rng(3)
    start = m.state(rho=1.0 + rng.uniform(-0.01, 0.01, (n, n, n)), u=rng.uniform(-0.01, 0.01, (n, n, n, 3)))
    s2 = FluidSolver(m)
    m0, _ = s2.totals(start)
    m1, _ = s2.totals(out)
    s2.close()
    assert abs(m1 - m0) / m0 < 1e-12


@pytest.mark.parametrize("scheme", ["cli", "linear", "parabolic"])
def test_closed_box_keeps_its_mass(scheme, device):
    """A box closed on all six faces (half-way walls) with a sphere cut by the box's own wall, stirred
    from a random start and pushed by a body force: the interpolated links with the mass fix keep the
    box's mass to round-off over 200 steps (fp64; unfixed, the linear rule loses ~1e-9 a step)."""
    n = 10
    links = sphere_links((n, n, n), (False, False, False), [[n / 2, n / 2 + 0.2, 1.4]], [3.3], device=device)
    m = FluidModel(shape=(n, n, n), tau=0.7, precision="fp64", body_force=(2e-6, 1e-6, 0.0),
                   periodic=(False, False, False), device=device)
    m.set_solid_links(links, scheme)
    s = FluidSolver(m)
    rng = np.random.default_rng(5)
    start = m.state(rho=1.0 + rng.uniform(-0.01, 0.01, (n, n, n)), u=rng.uniform(-0.01, 0.01, (n, n, n, 3)))
    m0, _ = s.totals(start)
    out = s.run(start, m.state(), 200)
    m1, _ = s.totals(out)
    s.close()
    assert links.count > 100 and abs(m1 - m0) / m0 < 1e-12, (links.count, m1 - m0)


@pytest.mark.parametrize("scheme,taus", [("cli", (0.6, 1.0, 2.0)), ("parabolic", (0.7, 1.0, 2.0))])
def test_sharp_permeability_does_not_depend_on_tau(scheme, taus, device):
    """TRT with Λ = 3/16 and the central linear interpolation or the parabolic rule: one steady
    flow for every τ."""
    ks = [sc_array_sharp(8, 0.216, tau=t, interpolation=scheme, device=device)["K"] for t in taus]
    assert (max(ks) - min(ks)) / np.mean(ks) < 2e-3, ks


@pytest.mark.parametrize("phi", [0.125, 0.216, 0.343])
def test_zick_homsy_interpolated_12_cells(phi, device):
    """CLI at 12 cells per diameter: within 3.5 % of Zick & Homsy (measured −0.3 / +1.7 / +2.9 %)."""
    r = sc_array_sharp(12, phi, interpolation="cli", device=device)
    err = r["K"] / ZH[phi] - 1.0
    assert abs(err) < 0.035, err
    assert r["rules"]["cli"] > 0.9 * r["links"]


@pytest.mark.parametrize("phi", [0.125, 0.216, 0.343])
def test_zick_homsy_parabolic_12_cells(phi, device):
    """The parabolic rule at 12 cells per diameter: within 1 % of Zick & Homsy (measured −0.51 /
    −0.03 / +0.10 %; the CLI −0.3 / +1.7 / +2.9 %)."""
    r = sc_array_sharp(12, phi, interpolation="parabolic", device=device)
    err = r["K"] / ZH[phi] - 1.0
    assert abs(err) < 0.01, err
    assert r["rules"]["parabolic"] > 0.6 * r["links"]


@pytest.mark.parametrize("scheme", ["cli", "parabolic"])
@pytest.mark.parametrize("precision", ["fp16", "fp64"])
def test_interpolated_links_in_every_precision(precision, scheme, device):
    """fp16 storage (the populations stay scaled: the rules' coefficients sum to 1, the parabolic
    rule's force term is scaled with them) and fp64 give the fp32 K of the sphere array."""
    ref = sc_array_sharp(8, 0.216, interpolation=scheme, device=device)["K"]
    k = sc_array_sharp(8, 0.216, interpolation=scheme, precision=precision, device=device)["K"]
    assert k == pytest.approx(ref, rel=3e-3 if precision == "fp16" else 1e-4)
