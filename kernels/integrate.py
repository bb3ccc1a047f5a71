"""DEM time integration kernels (imports warp only).

Scheme: symplectic (semi-implicit) Euler, first order, symplectic for the
conservative part of the contact force:

    v <- v + dt (F_contact + F_external + m g + m_v a_prev) / (m + m_v)
    x <- x + dt v
    w <- w + dt (T_contact + T_external + I_v alpha_prev) / (I + I_v)   (spheres: I = 2/5 m R^2)

m_v, I_v: the virtual mass and inertia of Schwarz, Kempe & Froehlich (2015) that stabilise the
explicit coupling of light grains (zero without a fluid); a_prev, alpha_prev: the grain's mean
accelerations over the last fluid step (written by the coupling).
    q <- normalize(q + dt/2 (w, 0) * q)             (orientation quaternion, world-frame w)

Positions on periodic axes are wrapped back into [box_lo, box_lo + box_len).
"""

import warp as wp


@wp.kernel
def integrate_particles(
    positions_in: wp.array(dtype=wp.vec3),
    velocities_in: wp.array(dtype=wp.vec3),
    angular_velocities_in: wp.array(dtype=wp.vec3),
    orientations_in: wp.array(dtype=wp.quat),
    contact_force: wp.array(dtype=wp.vec3),
    contact_torque: wp.array(dtype=wp.vec3),
    external_force: wp.array(dtype=wp.vec3),
    external_torque: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    inertia: wp.array(dtype=float),
    virtual_mass: wp.array(dtype=float),
    virtual_inertia: wp.array(dtype=float),
    virtual_accel: wp.array(dtype=wp.vec3),
    virtual_alpha: wp.array(dtype=wp.vec3),
    fixed: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    dt: float,
    box_lo: wp.vec3,
    box_len: wp.vec3,
    periodic: wp.vec3i,
    positions_out: wp.array(dtype=wp.vec3),
    velocities_out: wp.array(dtype=wp.vec3),
    angular_velocities_out: wp.array(dtype=wp.vec3),
    orientations_out: wp.array(dtype=wp.quat),
):
    i = wp.tid()
    x = positions_in[i]
    v = velocities_in[i]
    w = angular_velocities_in[i]
    q = orientations_in[i]
    if fixed[i] == 0:
        m = mass[i]
        mv = virtual_mass[i]
        iv = virtual_inertia[i]
        if mv > 0.0:  # (the plain branch keeps the arithmetic of runs without a virtual mass bit for bit)
            v = v + dt * (contact_force[i] + external_force[i] + m * gravity + mv * virtual_accel[i]) / (m + mv)
            w = w + dt * (contact_torque[i] + external_torque[i] + iv * virtual_alpha[i]) / (inertia[i] + iv)
        else:
            v = v + dt * ((contact_force[i] + external_force[i]) / m + gravity)
            w = w + dt * (contact_torque[i] + external_torque[i]) / inertia[i]
    x = x + dt * v
    for a in range(3):
        if periodic[a] != 0:
            xa = x[a] - box_len[a] * wp.floor((x[a] - box_lo[a]) / box_len[a])
            if a == 0:
                x = wp.vec3(xa, x[1], x[2])
            elif a == 1:
                x = wp.vec3(x[0], xa, x[2])
            else:
                x = wp.vec3(x[0], x[1], xa)
    dq = wp.quat(w[0], w[1], w[2], 0.0) * q
    q = wp.normalize(wp.quat(q[0] + 0.5 * dt * dq[0], q[1] + 0.5 * dt * dq[1], q[2] + 0.5 * dt * dq[2], q[3] + 0.5 * dt * dq[3]))
    positions_out[i] = x
    velocities_out[i] = v
    angular_velocities_out[i] = w
    orientations_out[i] = q


@wp.kernel
def advance_walls(
    wall_points_in: wp.array(dtype=wp.vec3),
    wall_velocities: wp.array(dtype=wp.vec3),
    dt: float,
    wall_points_out: wp.array(dtype=wp.vec3),
):
    w = wp.tid()
    wall_points_out[w] = wall_points_in[w] + dt * wall_velocities[w]


@wp.kernel
def kinetic_energy(
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    inertia: wp.array(dtype=float),
    energy_out: wp.array(dtype=float),
):
    """energy_out[0] += translational + rotational kinetic energy; energy_out[1] = max |v|."""
    i = wp.tid()
    v = velocities[i]
    w = angular_velocities[i]
    wp.atomic_add(energy_out, 0, 0.5 * mass[i] * wp.dot(v, v) + 0.5 * inertia[i] * wp.dot(w, w))
    wp.atomic_max(energy_out, 1, wp.length(v))


@wp.kernel
def step_rates(
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    velocities_start: wp.array(dtype=wp.vec3),
    angular_velocities_start: wp.array(dtype=wp.vec3),
    inv_dt: float,
    accel_out: wp.array(dtype=wp.vec3),
    alpha_out: wp.array(dtype=wp.vec3),
):
    """Mean accelerations over the last fluid step (the virtual-mass terms of the next one)."""
    i = wp.tid()
    accel_out[i] = (velocities[i] - velocities_start[i]) * inv_dt
    alpha_out[i] = (angular_velocities[i] - angular_velocities_start[i]) * inv_dt
