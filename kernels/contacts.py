"""DEM contact kernels: neighbour (Verlet) list on a hash grid, Hertz-Mindlin forces, history.

Imports warp only. Conventions:

* positions are float32 SI metres; periodic axes use the minimum image
  (``box_len[a] > 0`` and ``periodic[a] != 0``);
* the neighbour list is a *half* list: slot ``k`` of particle ``i`` holds a partner
  ``j > i`` whose surface was within ``skin`` of ``i``'s surface at the last build;
* the tangential spring ``xi[i, k]`` (contact history) lives in the same slot as its
  partner id; on a rebuild it is carried over by matching the partner id
  (``rebuild_neighbour_list``) and it is zeroed as soon as the pair separates;
* wall contacts have one history slot per (particle, wall).

Contact law (SPEC.md section 2, the LIGGGHTS / DEM-Engine form)::

    S_n = 2 E* sqrt(R* d)            S_t = 8 G* sqrt(R* d)
    g_n = -2 sqrt(5/6) beta sqrt(S_n m*) >= 0     (beta = ln e / sqrt(ln^2 e + pi^2) <= 0)
    g_t = -2 sqrt(5/6) beta sqrt(S_t m*) >= 0
    F_n = 4/3 E* sqrt(R*) d^1.5 + g_n v_approach   (clamped >= 0, never attractive)
    xi  = rotate xi onto the current tangent plane (magnitude kept), xi += v_t dt
    F_t = -S_t xi - g_t v_t,  |F_t| <= mu F_n   (on sliding xi = -F_t / S_t)

``v_t`` is the tangential velocity of i's contact point relative to j's, so the
damping ``-g_t v_t`` opposes sliding (SPEC writes the damping term with beta, whose
sign is negative; the coefficient used here is the positive g_t).
"""

import warp as wp

SQRT_5_6 = wp.constant(0.9128709291752769)


@wp.struct
class ContactParams:
    """Pair constants for one material pair (particle-particle)."""

    e_star: float  # effective Young's modulus E*
    g_star: float  # effective shear modulus G*
    beta: float  # ln e / sqrt(ln^2 e + pi^2)  (<= 0)
    mu: float  # sliding friction coefficient
    mu_r: float  # rolling resistance coefficient (0: off)


@wp.func
def minimum_image(d: wp.vec3, box_len: wp.vec3, periodic: wp.vec3i):
    r = d
    if periodic[0] != 0:
        r = wp.vec3(r[0] - box_len[0] * wp.floor(r[0] / box_len[0] + 0.5), r[1], r[2])
    if periodic[1] != 0:
        r = wp.vec3(r[0], r[1] - box_len[1] * wp.floor(r[1] / box_len[1] + 0.5), r[2])
    if periodic[2] != 0:
        r = wp.vec3(r[0], r[1], r[2] - box_len[2] * wp.floor(r[2] / box_len[2] + 0.5))
    return r


@wp.kernel
def displacement_check(
    positions: wp.array(dtype=wp.vec3),
    positions_at_build: wp.array(dtype=wp.vec3),
    half_skin: float,
    box_len: wp.vec3,
    periodic: wp.vec3i,
    flags_out: wp.array(dtype=wp.int32),
):
    """flags_out[0] = 1 if some particle moved more than half_skin since the last build;
    flags_out[1] = 1 + index of a particle with a non-finite position (0: none)."""
    i = wp.tid()
    x = positions[i]
    if not (wp.isfinite(x[0]) and wp.isfinite(x[1]) and wp.isfinite(x[2])):
        wp.atomic_max(flags_out, 1, i + 1)
        flags_out[0] = 1
        return
    d = minimum_image(x - positions_at_build[i], box_len, periodic)
    if wp.dot(d, d) > half_skin * half_skin:
        flags_out[0] = 1


@wp.kernel
def count_event(counter: wp.array(dtype=wp.int32)):
    """counter[0] += 1 (device-side event counters, e.g. rebuilds inside a graph)."""
    counter[0] = counter[0] + 1


@wp.func
def lookup_history(
    old_count: wp.array(dtype=wp.int32),
    old_neighbours: wp.array2d(dtype=wp.int32),
    old_xi: wp.array2d(dtype=wp.vec3),
    i: int,
    j: int,
):
    n_old = old_count[i]
    for k in range(n_old):
        if old_neighbours[i, k] == j:
            return old_xi[i, k]
    return wp.vec3(0.0, 0.0, 0.0)


@wp.kernel
def rebuild_neighbour_list(
    grid: wp.uint64,
    positions: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    query_radius: float,
    skin: float,
    box_lo: wp.vec3,
    box_len: wp.vec3,
    periodic: wp.vec3i,
    old_count: wp.array(dtype=wp.int32),
    old_neighbours: wp.array2d(dtype=wp.int32),
    old_xi: wp.array2d(dtype=wp.vec3),
    max_neighbours: int,
    count_out: wp.array(dtype=wp.int32),
    neighbours_out: wp.array2d(dtype=wp.int32),
    xi_out: wp.array2d(dtype=wp.vec3),
    positions_at_build_out: wp.array(dtype=wp.vec3),
    overflow_out: wp.array(dtype=wp.int32),
):
    """Half Verlet list (partners j > i with surface gap < skin), history carried by id.

    Periodic images are found by querying the grid again at the shifted point
    x_i + s L for each periodic axis where x_i lies within query_radius of a face.
    """
    i = wp.tid()
    xi_pos = positions[i]
    ri = radius[i]
    n = int(0)
    overflow = int(0)
    for sx in range(-1, 2):
        for sy in range(-1, 2):
            for sz in range(-1, 2):
                use = True
                s = wp.vec3(float(sx), float(sy), float(sz))
                for a in range(3):
                    sa = s[a]
                    if sa != 0.0:
                        if periodic[a] == 0:
                            use = False
                        elif sa > 0.0 and xi_pos[a] - box_lo[a] >= query_radius:
                            use = False
                        elif sa < 0.0 and box_lo[a] + box_len[a] - xi_pos[a] >= query_radius:
                            use = False
                if use:
                    p = wp.vec3(xi_pos[0] + s[0] * box_len[0], xi_pos[1] + s[1] * box_len[1], xi_pos[2] + s[2] * box_len[2])
                    query = wp.hash_grid_query(grid, p, query_radius)
                    j = int(0)
                    while wp.hash_grid_query_next(query, j):
                        if j > i:
                            d = positions[j] - p
                            reach = ri + radius[j] + skin
                            if wp.dot(d, d) < reach * reach:
                                if n < max_neighbours:
                                    neighbours_out[i, n] = j
                                    xi_out[i, n] = lookup_history(old_count, old_neighbours, old_xi, i, j)
                                    n += 1
                                else:
                                    overflow += 1
    count_out[i] = n
    positions_at_build_out[i] = xi_pos
    if overflow > 0:
        wp.atomic_add(overflow_out, 0, overflow)
        wp.atomic_max(overflow_out, 1, n + overflow)


@wp.func
def hertz_mindlin(
    n: wp.vec3,
    overlap: float,
    v_rel: wp.vec3,
    xi_old: wp.vec3,
    r_eff: float,
    m_eff: float,
    e_star: float,
    g_star: float,
    beta: float,
    mu: float,
    dt: float,
):
    """Force on body i (normal n points from i to the partner) and the updated spring.

    Returns (F_i, |F_n|, xi_new)."""
    sqrt_rd = wp.sqrt(r_eff * overlap)
    s_n = 2.0 * e_star * sqrt_rd
    s_t = 8.0 * g_star * sqrt_rd
    g_n = -2.0 * SQRT_5_6 * beta * wp.sqrt(s_n * m_eff)
    g_t = -2.0 * SQRT_5_6 * beta * wp.sqrt(s_t * m_eff)

    v_approach = wp.dot(v_rel, n)
    fn = (4.0 / 3.0) * e_star * sqrt_rd * overlap + g_n * v_approach
    fn = wp.max(fn, 0.0)

    v_t = v_rel - v_approach * n
    # rotate the stored spring onto the current tangent plane, keeping its length
    xi_len = wp.length(xi_old)
    xi = xi_old - wp.dot(xi_old, n) * n
    xi_t_len = wp.length(xi)
    if xi_t_len > 0.0:
        xi = xi * (xi_len / xi_t_len)
    xi = xi + v_t * dt

    ft = -s_t * xi - g_t * v_t
    ft_len = wp.length(ft)
    f_max = mu * fn
    if ft_len > f_max:
        if ft_len > 0.0:
            ft = ft * (f_max / ft_len)
        else:
            ft = wp.vec3(0.0, 0.0, 0.0)
        if s_t > 0.0:
            xi = -ft / s_t
        else:
            xi = wp.vec3(0.0, 0.0, 0.0)
    return -fn * n + ft, fn, xi


@wp.kernel
def particle_contacts(
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    inertia: wp.array(dtype=float),
    neighbour_count: wp.array(dtype=wp.int32),
    neighbours: wp.array2d(dtype=wp.int32),
    params: ContactParams,
    box_len: wp.vec3,
    periodic: wp.vec3i,
    dt: float,
    xi: wp.array2d(dtype=wp.vec3),
    force_out: wp.array(dtype=wp.vec3),
    torque_out: wp.array(dtype=wp.vec3),
    normal_force_out: wp.array2d(dtype=float),
    contact_number_out: wp.array(dtype=wp.int32),
    contact_count_out: wp.array(dtype=wp.int32),
):
    """Particle-particle Hertz-Mindlin forces; xi (history) is read and updated in place.
    normal_force_out[i, k] = |F_n| of slot k (0 when not touching), for rolling resistance.

    force_out / torque_out are accumulated with atomics (both partners)."""
    i = wp.tid()
    x_i = positions[i]
    v_i = velocities[i]
    w_i = angular_velocities[i]
    r_i = radius[i]
    m_i = mass[i]
    f_i = wp.vec3(0.0, 0.0, 0.0)
    t_i = wp.vec3(0.0, 0.0, 0.0)
    n_contacts = int(0)
    for k in range(neighbour_count[i]):
        j = neighbours[i, k]
        d = minimum_image(positions[j] - x_i, box_len, periodic)
        dist = wp.length(d)
        r_j = radius[j]
        overlap = r_i + r_j - dist
        if overlap <= 0.0 or dist <= 0.0:
            xi[i, k] = wp.vec3(0.0, 0.0, 0.0)  # separated: history dropped
            normal_force_out[i, k] = 0.0
            continue
        n = d / dist
        w_j = angular_velocities[j]
        v_rel = v_i - velocities[j] + wp.cross(r_i * w_i + r_j * w_j, n)
        r_eff = r_i * r_j / (r_i + r_j)
        m_j = mass[j]
        m_eff = m_i * m_j / (m_i + m_j)
        f, fn, xi_new = hertz_mindlin(
            n, overlap, v_rel, xi[i, k], r_eff, m_eff, params.e_star, params.g_star, params.beta, params.mu, dt
        )
        xi[i, k] = xi_new
        normal_force_out[i, k] = fn
        ft = f + fn * n  # tangential part of the force on i
        f_i += f
        t_i += wp.cross(r_i * n, ft)
        wp.atomic_sub(force_out, j, f)
        wp.atomic_add(torque_out, j, wp.cross(r_j * n, ft))
        wp.atomic_add(contact_number_out, j, 1)
        n_contacts += 1
    wp.atomic_add(force_out, i, f_i)
    wp.atomic_add(torque_out, i, t_i)
    if n_contacts > 0:
        wp.atomic_add(contact_count_out, 0, n_contacts)
        wp.atomic_add(contact_number_out, i, n_contacts)


@wp.kernel
def wall_contacts(
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    inertia: wp.array(dtype=float),
    wall_points: wp.array(dtype=wp.vec3),
    wall_normals: wp.array(dtype=wp.vec3),
    wall_velocities: wp.array(dtype=wp.vec3),
    wall_params: wp.array(dtype=ContactParams),
    dt: float,
    wall_xi: wp.array2d(dtype=wp.vec3),
    force_out: wp.array(dtype=wp.vec3),
    torque_out: wp.array(dtype=wp.vec3),
    wall_force_out: wp.array(dtype=wp.vec3),
    wall_normal_force_out: wp.array2d(dtype=float),
    contact_number_out: wp.array(dtype=wp.int32),
    contact_count_out: wp.array(dtype=wp.int32),
):
    """Sphere-plane contacts (R* = R_i, m* = m_i). Walls are infinite planes whose
    normal points into the domain. wall_force_out[w] gets the force on wall w."""
    i = wp.tid()
    x_i = positions[i]
    r_i = radius[i]
    w_i = angular_velocities[i]
    f_i = wp.vec3(0.0, 0.0, 0.0)
    t_i = wp.vec3(0.0, 0.0, 0.0)
    for w in range(wall_points.shape[0]):
        nw = wall_normals[w]
        h = wp.dot(x_i - wall_points[w], nw)
        overlap = r_i - h
        if overlap <= 0.0:
            wall_xi[i, w] = wp.vec3(0.0, 0.0, 0.0)
            wall_normal_force_out[i, w] = 0.0
            continue
        n = -nw  # from the particle towards the wall
        v_rel = velocities[i] - wall_velocities[w] + wp.cross(r_i * w_i, n)
        p = wall_params[w]
        f, fn, xi_new = hertz_mindlin(n, overlap, v_rel, wall_xi[i, w], r_i, mass[i], p.e_star, p.g_star, p.beta, p.mu, dt)
        wall_xi[i, w] = xi_new
        wall_normal_force_out[i, w] = fn
        ft = f + fn * n
        f_i += f
        t_i += wp.cross(r_i * n, ft)
        wp.atomic_sub(wall_force_out, w, f)
        wp.atomic_add(contact_count_out, 1, 1)
        wp.atomic_add(contact_number_out, i, 1)
    wp.atomic_add(force_out, i, f_i)
    wp.atomic_add(torque_out, i, t_i)


@wp.func
def rolling_resistance_magnitude(omega_rel_pred: wp.vec3, limit: float, inv_inertia_sum: float, dt: float):
    """Constant directional rolling torque, applied implicitly: its magnitude is mu_r R* F_n
    unless a smaller torque stops the predicted relative rotation within this step (then it
    acts like static rolling friction and the contact does not creep or chatter).
    inv_inertia_sum is weighted by the contact numbers (c_i / I_i + c_j / I_j) so that the
    stopping torques of all contacts of a grain together never reverse its spin."""
    w = wp.length(omega_rel_pred)
    if limit <= 0.0 or w <= 0.0:
        return wp.vec3(0.0, 0.0, 0.0)
    t = wp.min(limit, w / (dt * inv_inertia_sum))
    return -t * omega_rel_pred / w


@wp.kernel
def rolling_resistance(
    angular_velocities: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    inertia: wp.array(dtype=float),
    torque_before: wp.array(dtype=wp.vec3),
    neighbour_count: wp.array(dtype=wp.int32),
    neighbours: wp.array2d(dtype=wp.int32),
    normal_force: wp.array2d(dtype=float),
    contact_number: wp.array(dtype=wp.int32),
    mu_r: float,
    dt: float,
    torque_out: wp.array(dtype=wp.vec3),
):
    """Pair rolling resistance M = -mu_r R* |F_n| w_rel/|w_rel| (w_rel = w_i - w_j), using the
    relative rotation predicted from torque_before (contact + external torques)."""
    i = wp.tid()
    w_i = angular_velocities[i] + dt * torque_before[i] / inertia[i]
    for k in range(neighbour_count[i]):
        fn = normal_force[i, k]
        if fn > 0.0:
            j = neighbours[i, k]
            w_j = angular_velocities[j] + dt * torque_before[j] / inertia[j]
            r_eff = radius[i] * radius[j] / (radius[i] + radius[j])
            inv_sum = float(contact_number[i]) / inertia[i] + float(contact_number[j]) / inertia[j]
            t = rolling_resistance_magnitude(w_i - w_j, mu_r * r_eff * fn, inv_sum, dt)
            wp.atomic_add(torque_out, i, t)
            wp.atomic_sub(torque_out, j, t)


@wp.kernel
def wall_rolling_resistance(
    angular_velocities: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    inertia: wp.array(dtype=float),
    torque_before: wp.array(dtype=wp.vec3),
    wall_params: wp.array(dtype=ContactParams),
    wall_normal_force: wp.array2d(dtype=float),
    contact_number: wp.array(dtype=wp.int32),
    dt: float,
    torque_out: wp.array(dtype=wp.vec3),
):
    """Wall rolling resistance (R* = R_i, wall at rest in rotation)."""
    i = wp.tid()
    w_i = angular_velocities[i] + dt * torque_before[i] / inertia[i]
    for w in range(wall_params.shape[0]):
        fn = wall_normal_force[i, w]
        if fn > 0.0:
            t = rolling_resistance_magnitude(
                w_i, wall_params[w].mu_r * radius[i] * fn, float(contact_number[i]) / inertia[i], dt
            )
            wp.atomic_add(torque_out, i, t)


@wp.kernel
def add_vec3(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = a[i] + b[i]


@wp.kernel
def max_overlap(
    positions: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    neighbour_count: wp.array(dtype=wp.int32),
    neighbours: wp.array2d(dtype=wp.int32),
    box_len: wp.vec3,
    periodic: wp.vec3i,
    worst_out: wp.array(dtype=float),
    worst_pair_out: wp.array(dtype=wp.int32),
):
    """worst_out[i] = max over partners of overlap / min(r_i, r_j); partner in worst_pair_out[i]."""
    i = wp.tid()
    worst = float(0.0)
    partner = int(-1)
    for k in range(neighbour_count[i]):
        j = neighbours[i, k]
        d = minimum_image(positions[j] - positions[i], box_len, periodic)
        rel = (radius[i] + radius[j] - wp.length(d)) / wp.min(radius[i], radius[j])
        if rel > worst:
            worst = rel
            partner = j
    worst_out[i] = worst
    worst_pair_out[i] = partner
