"""The equations of motion of a spacecraft in plain NumPy: a benchmark baseline and an
independent check of ``csisynth.modelgen.equations.eom``.

Same model as ``csisynth.modelgen.equations.eom`` with ``second_order_terms = false`` (mass properties of
the undeformed structure), formed numerically instead of symbolically. Every body
frame's velocity is linear in the generalised speeds u (bus velocity and rate, modal
rates, joint rates, wheel speeds; prescribed joint rates last): z_b = G_b(theta) u in
the body's own frame, G_b built by a recursion down the joint tree. The body's mass
matrix Mb_b about its frame origin is then constant (rigid bodies, wheels, and flexible
bodies by their modal invariants), so

    T = 1/2 u^T M u,   M = sum_b G_b^T Mb_b G_b,   p = M u,

and Lagrange's equations in quasi-coordinates for the bus speeds (v, w) and ordinary
ones for the shape coordinates read

    M u' + M' u - dT/dtheta + [w x p_v; w x p_w + v x p_v; 0] = Q.

Only the joint angles theta move the geometry. Turning joint axis k (the axis s_k in the
frame of the joint's child) turns the velocity of every body beyond it that comes from
the speeds before it: dG_b/dtheta_k = -skew6(s_k) G_b over those columns, carried down
the tree by the same transforms as G. That gives M' u = sum_b (G_b'^T h_b + G_b^T Mb_b G_b' u)
and dT/dtheta_k = sum_b h_b . (dG_b/dtheta_k) u, with h_b = Mb_b z_b.

On an orbit with ``gravity_gradient``, the bus rows also get the gravity-gradient torque
3 n^2 r x (J r) of the whole observatory (r the unit vector from the Earth's centre to the
reference orbit position in bus axes, n the mean motion, J the inertia about the centre
of mass from the rigid block of M).

Parameters are the nominal values of the spacecraft description; controller blocks are
not modelled: a plant input that a block drives is held at zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from csisynth.modelgen.contract.tables import SignalTable
    from csisynth.modelgen.description.spec import Driver, Spacecraft

TWO_PI = 2 * math.pi


def skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (numpy.cross costs ten times more on short vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def quaternion_dcm(q: np.ndarray) -> np.ndarray:
    """Body -> inertial direction cosines of a scalar-first quaternion (normalised first)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_rate(q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """dq/dt = 1/2 q (x) [0, w] for the body-frame rate ``w``."""
    q0, q1, q2, q3 = q
    return 0.5 * np.array(
        [
            -q1 * w[0] - q2 * w[1] - q3 * w[2],
            q0 * w[0] + q2 * w[2] - q3 * w[1],
            q0 * w[1] + q3 * w[0] - q1 * w[2],
            q0 * w[2] + q1 * w[1] - q2 * w[0],
        ]
    )


def driver_motion(d: Driver, t: float) -> tuple[float, float, float]:
    """Angle, rate and acceleration of a kinematic driver at time ``t`` (csisynth.modelgen.equations.drivers)."""
    if d.kind == "sine":
        w = TWO_PI * d.frequency
        arg = w * t + d.phase
        return d.amplitude * math.sin(arg), d.amplitude * w * math.cos(arg), -d.amplitude * w * w * math.sin(arg)
    tau = t - d.t0
    if d.period > 0:
        cycles = math.floor(tau / d.period)
        local = tau - cycles * d.period
        angle = 0.0 if tau < 0 else cycles * sum(d.increments)
    else:
        local, angle = tau, 0.0
    rate = accel = 0.0
    T = d.step_time
    for t_i, d_i in zip(d.times, d.increments):
        s = (local - t_i) / T
        if s >= 1:
            angle += d_i
        elif s > 0:  # cycloidal rise: zero rate and acceleration at both ends
            angle += d_i * (s - math.sin(TWO_PI * s) / TWO_PI)
            rate += d_i / T * (1 - math.cos(TWO_PI * s))
            accel += d_i / T**2 * TWO_PI * math.sin(TWO_PI * s)
    return angle, rate, accel


def rigid_mass_matrix(mass: float, first_moment: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """6x6 mass matrix of a body about its frame origin, for z = [v; w] in the body frame:
    T = 1/2 (m v.v + 2 v.(w x S) + w.J w), S the first moment, J the inertia about the origin."""
    Mb = np.zeros((6, 6))
    Mb[:3, :3] = mass * np.eye(3)
    Mb[:3, 3:] = -skew(first_moment)
    Mb[3:, :3] = skew(first_moment)
    Mb[3:, 3:] = inertia
    return Mb


def node_transform(rho: np.ndarray) -> np.ndarray:
    """[v; w] of the frame origin -> [v; w] of the point ``rho`` (same frame)."""
    X = np.eye(6)
    X[:3, 3:] = -skew(rho)
    return X


@dataclass
class _Axis:
    """One joint axis: its drive, its speed's column in u, its states and inputs."""

    label: str  # "<joint>.axis<i>"
    axis: np.ndarray  # in the frame after the previous axes of the joint
    kind: str  # free, kinematic, dynamic
    drive: object
    column: int = -1  # its speed in u
    states: dict = field(default_factory=dict)  # "angle", "rate", "motor_angle" -> state index
    inputs: dict = field(default_factory=dict)  # "torque" or "motor_rate" -> input index or None

    def __post_init__(self):
        self.K = skew(self.axis)
        self.K2 = self.K @ self.K

    def rotation(self, angle: float) -> np.ndarray:
        """Rotation by ``angle`` (rad) about the axis (Rodrigues)."""
        return np.eye(3) + math.sin(angle) * self.K + (1 - math.cos(angle)) * self.K2


@dataclass
class _Body:
    """One body: its constant mass matrix and how it hangs on its parent."""

    name: str
    Mb: np.ndarray  # mass matrix about the frame origin, rows [v; w; eta_dot]
    nodes: dict  # node -> (position, 6 x n mode shapes or None)
    modes: slice | None = None  # its modal speeds in u (flexible bodies)
    parent: str = ""
    orientation: np.ndarray = None  # joint frame in the parent frame
    X: np.ndarray = None  # parent origin [v; w] -> attachment node [v; w]
    shapes: np.ndarray = None  # the parent's mode shapes at the attachment node
    axes: list = field(default_factory=list)


class NumpyModel:
    """xdot(t, x, u) of a spacecraft, with the state and input layout of its generated Plant."""

    def __init__(self, craft: Spacecraft, states: SignalTable, inputs: SignalTable):
        if craft.second_order_terms:
            raise ValueError("the NumPy model covers second_order_terms = false only")
        self.n_states = states.size

        def state(label):  # a slice for a vector, an int for a scalar
            e = states.entry(label)
            return e.slice if e.size > 1 else e.offset

        def external(label):  # None: a plant input driven by a block, held at 0
            if label not in inputs:
                return None
            e = inputs.entry(label)
            return e.slice if e.size > 1 else e.offset

        self.i_pos, self.i_quat = state("bus.position"), state("bus.quaternion")
        self.i_vel, self.i_rate = state("bus.velocity"), state("bus.rate")
        self.in_force, self.in_torque = external("bus.force"), external("bus.torque")

        # speeds u: [v, w, modal rates, free joint rates, wheel speeds, prescribed joint rates]
        col = 6
        self.bodies: dict[str, _Body] = {}
        for rb in (craft.bus, *craft.rigid_bodies):
            c = np.array(rb.center_of_mass)
            J_o = np.array(rb.inertia) + rb.mass * (c @ c * np.eye(3) - np.outer(c, c))
            nodes = {k: (np.array(r), None) for k, r in rb.nodes.items()}
            self.bodies[rb.name] = _Body(rb.name, rigid_mass_matrix(rb.mass, rb.mass * c, J_o), nodes)
        self.flex = []
        for fb in craft.flexible_bodies:
            md, n = fb.modal, fb.modal.n_modes
            Mb = np.zeros((6 + n, 6 + n))
            Mb[:6, :6] = rigid_mass_matrix(md.mass, np.asarray(md.first_moment), np.asarray(md.inertia))
            Mb[:3, 6:] = md.translation_participation
            Mb[3:6, 6:] = md.rotation_participation
            Mb[6:, :6] = Mb[:6, 6:].T
            Mb[6:, 6:] = np.eye(n)
            nodes = {
                k: (np.asarray(md.node_positions[i]), np.vstack([md.node_translation[i], md.node_rotation[i]]))
                for i, k in enumerate(md.node_names)
            }
            body = _Body(fb.name, Mb, nodes, slice(col, col + n))
            self.bodies[fb.name] = body
            omega = TWO_PI * np.asarray(md.frequency)
            self.flex.append(
                (
                    body,
                    state(f"{fb.name}.eta"),
                    state(f"{fb.name}.eta_dot"),
                    omega**2,
                    2 * np.asarray(md.damping) * omega,
                )
            )
            col += n

        self.axes: list[_Axis] = []
        for j in craft.joints:
            child, parent = self.bodies[j.child], self.bodies[j.parent]
            rho, child.shapes = parent.nodes[j.parent_node]
            child.parent, child.orientation, child.X = j.parent, np.array(j.orientation), node_transform(rho)
            for i, (axis, drive) in enumerate(zip(j.axes, j.drives)):
                lab = f"{j.name}.axis{i}"
                ax = _Axis(lab, np.array(axis), drive.kind, drive)
                if drive.kind != "kinematic":
                    ax.column, col = col, col + 1
                    ax.states = {"angle": state(f"{lab}.angle"), "rate": state(f"{lab}.rate")}
                    if drive.kind == "free":
                        ax.inputs = {"torque": external(f"{lab}.torque")}
                    else:
                        ax.states["motor_angle"] = state(f"{lab}.motor_angle")
                        ax.inputs = {"motor_rate": external(f"{lab}.motor_rate")}
                child.axes.append(ax)
                self.axes.append(ax)
        self.wheels = [
            (wh, col + i, state(f"{wh.name}.speed"), external(f"{wh.name}.torque")) for i, wh in enumerate(craft.wheels)
        ]
        col += len(craft.wheels)
        self.n_free = col
        self.prescribed = [ax for ax in self.axes if ax.kind == "kinematic"]
        for ax in self.prescribed:
            ax.column, col = col, col + 1
        self.n_speeds = col

        # constant parts: the bus Jacobian, and the wheel rotors (rate w + axis * speed)
        self.G_bus = np.zeros((6, col))
        self.G_bus[:, :6] = np.eye(6)
        self.M_wheels = np.zeros((col, col))
        for wh, k, _, _ in self.wheels:
            a = np.array(wh.axis)
            J_w = wh.spin_inertia * np.outer(a, a) + wh.transverse_inertia * (np.eye(3) - np.outer(a, a))
            G = np.zeros((3, col))
            G[:, 3:6] = np.eye(3)
            G[:, k] = a
            self.M_wheels += G.T @ J_w @ G
        # bodies in tree order (a parent before its children)
        order, pending = ["bus"], [j.child for j in craft.joints]
        while pending:
            for name in list(pending):
                if self.bodies[name].parent in order:
                    order.append(name)
                    pending.remove(name)
        self.order = [self.bodies[name] for name in order]
        # thrusters: (max force, the node's [v; w] from its body's, shapes there, direction, input)
        self.orbit = craft.orbit if craft.orbit is not None and craft.orbit.gravity_gradient else None
        self.thrusters = []
        for th in craft.thrusters:
            rho, shapes = self.bodies[th.body].nodes[th.node]
            self.thrusters.append(
                (
                    th.max_force,
                    th.body,
                    node_transform(rho),
                    shapes,
                    np.array(th.direction),
                    external(f"{th.name}.thrust"),
                )
            )
        # disturbances: (body, the node's [v; w] from its body's, shapes there, force and torque inputs)
        self.disturbances = []
        for d in craft.disturbances:
            rho, shapes = self.bodies[d.body].nodes[d.node]
            self.disturbances.append(
                (d.body, node_transform(rho), shapes, external(f"{d.name}.force"), external(f"{d.name}.torque"))
            )

    # ---- kinematics --------------------------------------------------------------
    def joint_motion(self, t: float, x: np.ndarray) -> dict:
        """Angle, rate and (prescribed axes only) acceleration of every joint axis."""
        out = {}
        for ax in self.axes:
            if ax.kind == "kinematic":
                out[ax.label] = driver_motion(ax.drive.driver, t)
            else:
                out[ax.label] = (x[ax.states["angle"]], x[ax.states["rate"]], 0.0)
        return out

    def jacobians(self, motion: dict):
        """Body-frame Jacobians G_b (6 x n_speeds: [v; w] of each frame origin) and their
        derivatives in the joint angles, {body: [(axis, dG_b/dtheta_axis), ...]}."""
        G = {"bus": self.G_bus}
        dG = {"bus": []}
        for body in self.order[1:]:
            X = body.X
            B = X @ G[body.parent]
            if body.shapes is not None:
                B[:, self.bodies[body.parent].modes] += body.shapes
            # rotation of the child frame relative to the parent, axis by axis
            R = body.orientation
            partial = [R]
            for ax in body.axes:
                R = R @ ax.rotation(motion[ax.label][0])
                partial.append(R)
            T6 = np.zeros((6, 6))
            T6[:3, :3] = T6[3:, 3:] = R.T
            Gc = T6 @ B
            derivs = [(ax, T6 @ (X @ D)) for ax, D in dG[body.parent]]  # axes further up the tree
            for i, ax in enumerate(body.axes):
                s = R.T @ partial[i] @ ax.axis  # axis i in the child frame
                Gc[3:, ax.column] = s
                S6 = np.zeros((6, 6))
                S6[:3, :3] = S6[3:, 3:] = skew(s)
                upstream = Gc.copy()
                for later in body.axes[i + 1 :]:
                    upstream[:, later.column] = 0.0
                derivs.append((ax, -S6 @ upstream))
            G[body.name], dG[body.name] = Gc, derivs
        return G, dG

    # ---- equations of motion --------------------------------------------------------
    def mass_and_bias(self, motion: dict, speeds: np.ndarray):
        """M, the velocity terms M' u - dT/dtheta + the quasi-coordinate terms, and the G_b."""
        G, dG = self.jacobians(motion)
        n = self.n_speeds
        M = self.M_wheels.copy()
        bias = np.zeros(n)
        for body in self.order:
            Gb, Mb = G[body.name], body.Mb
            MG = Mb[:, :6] @ Gb  # Mb times [G_b; rows picking the body's modal speeds]
            if body.modes is not None:
                MG[:, body.modes] += Mb[:, 6:]
                M[body.modes] += MG[6:]
            M += Gb.T @ MG[:6]
            h = MG @ speeds
            Gdot = np.zeros((6, n))
            for ax, D in dG[body.name]:
                Gdot += motion[ax.label][1] * D
                bias[ax.column] -= h[:6] @ (D @ speeds)  # -dT/dtheta
            a = Mb[:, :6] @ (Gdot @ speeds)
            bias += Gdot.T @ h[:6] + Gb.T @ a[:6]
            if body.modes is not None:
                bias[body.modes] += a[6:]
        p = M @ speeds
        v, w = speeds[0:3], speeds[3:6]
        bias[0:3] += cross(w, p[0:3])
        bias[3:6] += cross(w, p[3:6]) + cross(v, p[0:3])
        return M, bias, G

    def forces(self, x: np.ndarray, u_in: np.ndarray, G: dict) -> np.ndarray:
        """Generalised forces: inputs, modal stiffness and damping, drives, wheels, thrusters,
        disturbances (a node force through the node's velocity, a torque through its rate)."""
        Q = np.zeros(self.n_speeds)

        def inp(i):
            return inp_or_zero(u_in, i)

        if self.in_force is not None:
            Q[0:3] += u_in[self.in_force]
        if self.in_torque is not None:
            Q[3:6] += u_in[self.in_torque]
        for body, i_eta, i_eta_dot, w2, cw in self.flex:
            Q[body.modes] -= w2 * x[i_eta] + cw * x[i_eta_dot]
        for ax in self.axes:
            d = ax.drive
            if ax.kind == "free":
                Q[ax.column] += inp(ax.inputs["torque"])
            elif ax.kind == "dynamic":
                k_eff = d.stiffness / (1 + d.stiffness * d.residual_compliance)
                twist = x[ax.states["motor_angle"]] / d.gear_ratio - x[ax.states["angle"]]
                slip = inp(ax.inputs["motor_rate"]) / d.gear_ratio - x[ax.states["rate"]]
                Q[ax.column] += k_eff * twist + d.damping * slip
        for wh, k, i_speed, i_torque in self.wheels:
            tau = min(max(inp(i_torque), -wh.max_torque), wh.max_torque)
            speed = x[i_speed]
            if abs(speed) >= wh.max_speed and tau * speed > 0:
                tau = 0.0
            Q[k] += tau
        for max_force, body, X, shapes, direction, i_thrust in self.thrusters:
            thrust = min(max(inp(i_thrust), 0.0), max_force)
            if thrust != 0.0:
                Q += self.node_jacobian(G, body, X, shapes)[:3].T @ (direction * thrust)
        for body, X, shapes, i_force, i_torque in self.disturbances:
            load = np.zeros(6)  # [force; torque] in the body frame
            if i_force is not None:
                load[:3] = u_in[i_force]
            if i_torque is not None:
                load[3:] = u_in[i_torque]
            Q += self.node_jacobian(G, body, X, shapes).T @ load
        return Q

    def node_jacobian(self, G: dict, body: str, X: np.ndarray, shapes) -> np.ndarray:
        """[v; w] of a node in its body's frame over u (6 x n_speeds): the frame origin's
        carried to the node, plus the mode shapes (displacements; rotations, the slopes)."""
        J = X @ G[body]
        if shapes is not None:
            J[:, self.bodies[body].modes] += shapes
        return J

    def gravity_gradient(self, t: float, C_ib: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Gravity-gradient torque (bus axes) at time ``t`` on the circular reference orbit."""
        o = self.orbit
        arg = o.latitude_argument + o.mean_motion * t
        node = np.array([math.cos(o.raan), math.sin(o.raan), 0.0])
        ahead = np.array(
            [
                -math.sin(o.raan) * math.cos(o.inclination),
                math.cos(o.raan) * math.cos(o.inclination),
                math.sin(o.inclination),
            ]
        )
        r = C_ib.T @ (math.cos(arg) * node + math.sin(arg) * ahead)
        mass, S = M[0, 0], M[3:6, 0:3]  # S = m skew(c)
        c = np.array([S[2, 1], S[0, 2], S[1, 0]]) / mass
        J = M[3:6, 3:6] - mass * (c @ c * np.eye(3) - np.outer(c, c))
        return 3 * o.mean_motion**2 * cross(r, J @ r)

    def xdot(self, t: float, x: np.ndarray, u_in: np.ndarray) -> np.ndarray:
        """State derivative, laid out as the generated Plant's states (inputs as its inputs)."""
        x = np.asarray(x, dtype=float)
        motion = self.joint_motion(t, x)
        speeds = np.zeros(self.n_speeds)
        speeds[0:3], speeds[3:6] = x[self.i_vel], x[self.i_rate]
        for body, _, i_eta_dot, _, _ in self.flex:
            speeds[body.modes] = x[i_eta_dot]
        for ax in self.axes:
            speeds[ax.column] = motion[ax.label][1]
        for _, k, i_speed, _ in self.wheels:
            speeds[k] = x[i_speed]

        M, bias, G = self.mass_and_bias(motion, speeds)
        Q = self.forces(x, u_in, G)
        q = x[self.i_quat]
        C_ib = quaternion_dcm(q)
        if self.orbit is not None:
            Q[3:6] += self.gravity_gradient(t, C_ib, M)
        nf = self.n_free
        acc_prescribed = np.array([motion[ax.label][2] for ax in self.prescribed])
        acc = np.linalg.solve(M[:nf, :nf], (Q - bias)[:nf] - M[:nf, nf:] @ acc_prescribed)

        xd = np.zeros(self.n_states)
        xd[self.i_pos] = C_ib @ x[self.i_vel]
        xd[self.i_quat] = quaternion_rate(q, x[self.i_rate])
        xd[self.i_vel], xd[self.i_rate] = acc[0:3], acc[3:6]
        for body, i_eta, i_eta_dot, _, _ in self.flex:
            xd[i_eta] = x[i_eta_dot]
            xd[i_eta_dot] = acc[body.modes]
        for ax in self.axes:
            if ax.kind == "kinematic":
                continue
            xd[ax.states["angle"]] = x[ax.states["rate"]]
            xd[ax.states["rate"]] = acc[ax.column]
            if ax.kind == "dynamic":
                xd[ax.states["motor_angle"]] = inp_or_zero(u_in, ax.inputs["motor_rate"])
        for _, k, i_speed, _ in self.wheels:
            xd[i_speed] = acc[k]
        return xd


def inp_or_zero(u_in: np.ndarray, i) -> float:
    """An external input, or 0 for a plant input held by a (not modelled) block."""
    return 0.0 if i is None else u_in[i]
