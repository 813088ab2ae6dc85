"""Equations of motion of a spacecraft tree, as CasADi SX expressions.

Formulation: Lagrange's equations in quasi-coordinates (Boltzmann-Hamel) for the bus,
whose speeds are the bus-frame velocity v of its origin and the body rate w, and ordinary
Lagrange equations for the shape coordinates q (modal coordinates, joint angles), with
the kinetic energy T(q, u) built from the velocity of every body:

    d/dt dT/dv + w x dT/dv                 = F
    d/dt dT/dw + w x dT/dw + v x dT/dv     = tau
    d/dt dT/dq' - dT/dq + dV/dq             = Q

The mass matrix is the Hessian of T in the speeds. Flexible bodies use hybrid
coordinates with the modal invariants; without ``second_order_terms`` the mass
properties are those of the undeformed structure (the configuration seen by T has
eta = 0), which drops the change of mass properties with deformation and the Coriolis
and centripetal coupling of the modes. Line-of-sight outputs always use the true eta.

The linear system is solved by block elimination: the modal block of a flexible body
with nothing attached to it is exactly the identity, so only the Schur complement of
the remaining (rigid, joint, wheel and loaded-modal) speeds is factorised (Cholesky).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from . import drivers
from .rotations import axis_angle, dcm_to_euler321, quat_rate, quat_to_dcm, skew
from .spec import FlexibleBody, RigidBody, Spacecraft
from .symbols import SymbolTable

TWO_PI = 2 * math.pi


@dataclass
class Frame:
    """Pose and velocity of a body frame, all in bus-frame components."""

    r: ca.SX
    C: ca.SX
    v: ca.SX
    w: ca.SX


@dataclass
class Coordinate:
    """One shape coordinate and its speed (symbols). A prescribed one also carries its
    angle, rate and acceleration as functions of time, substituted after differentiation."""

    q: ca.SX
    u: ca.SX
    profile: tuple | None = None

    @property
    def prescribed(self) -> bool:
        return self.profile is not None


@dataclass
class Mechanics:
    """Everything the synthesis needs from the mechanics of one spacecraft."""

    xdot: ca.SX
    outputs: list[tuple[str, ca.SX, str]]
    plant_inputs: dict[str, tuple[ca.SX, str]]
    mass_matrix: ca.SX
    breakpoints: list = field(default_factory=list)


def _param_inertia(params: SymbolTable, label: str, inertia) -> ca.SX:
    j = np.array(inertia, dtype=float)
    names = {(0, 0): "xx", (1, 1): "yy", (2, 2): "zz", (0, 1): "xy", (0, 2): "xz", (1, 2): "yz"}
    sym = {k: params.scalar(f"{label}.inertia_{n}", "kg m^2", j[k]) for k, n in names.items()}
    rows = [[sym[tuple(sorted((i, k)))] for k in range(3)] for i in range(3)]
    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


class _Builder:
    def __init__(self, craft: Spacecraft, t: ca.SX, x: SymbolTable, u: SymbolTable, p: SymbolTable):
        self.craft, self.t, self.x, self.u, self.p = craft, t, x, u, p
        self.coords: list[Coordinate] = []
        self.eta: dict[str, ca.SX] = {}
        self.eta_dot: dict[str, ca.SX] = {}
        self.joint_coords: dict[str, list[Coordinate]] = {}
        self.state_derivs: list[ca.SX] = []  # derivatives of the non-speed states, in order
        self.outputs: list[tuple[str, ca.SX, str]] = []
        self.breakpoints: list = []

    # ---- states -------------------------------------------------------------------
    def declare_states(self):
        x = self.x
        self.r = x.add("bus.position", 3, "m")
        self.quat = x.add("bus.quaternion", 4, "1", [1, 0, 0, 0])
        self.v = x.add("bus.velocity", 3, "m/s")
        self.w = x.add("bus.rate", 3, "rad/s")
        for fb in self.craft.flexible_bodies:
            n = fb.modal.n_modes
            self.eta[fb.name] = x.add(f"{fb.name}.eta", n, "m kg^0.5")
            self.eta_dot[fb.name] = x.add(f"{fb.name}.eta_dot", n, "m kg^0.5/s")
            for k in range(n):
                self.coords.append(Coordinate(self.eta[fb.name][k], self.eta_dot[fb.name][k]))
        for j in self.craft.joints:
            cs = []
            for i, drive in enumerate(j.drives):
                lab = f"{j.name}.axis{i}"
                if drive.kind == "kinematic":
                    prof = drivers.profile(drive.driver, self.t, lab, self.p)
                    cs.append(Coordinate(ca.SX.sym(f"{lab}.q"), ca.SX.sym(f"{lab}.u"), prof))
                    self.breakpoints.append((lab, drive.driver))
                else:
                    q = x.scalar(f"{lab}.angle", "rad")
                    qd = x.scalar(f"{lab}.rate", "rad/s")
                    cs.append(Coordinate(q, qd))
            self.joint_coords[j.name] = cs
            self.coords.extend(cs)
        self.wheel_speed = {wh.name: x.scalar(f"{wh.name}.speed", "rad/s") for wh in self.craft.wheels}

    # ---- kinematics ------------------------------------------------------------
    def _mass_props(self, body: RigidBody):
        m = self.p.scalar(f"{body.name}.mass", "kg", body.mass)
        c = ca.vertcat(*[self.p.scalar(f"{body.name}.center_of_mass[{i}]", "m", body.center_of_mass[i])
                         for i in range(3)])
        return m, c, _param_inertia(self.p, body.name, body.inertia)

    def frames(self, deformed: bool) -> dict[str, Frame]:
        """Frames of all bodies; ``deformed`` selects whether eta moves the nodes."""
        out = {"bus": Frame(ca.SX.zeros(3), ca.SX.eye(3), self.v, self.w)}
        pending = list(self.craft.joints)
        while pending:
            for j in list(pending):
                if j.parent not in out:
                    continue
                pending.remove(j)
                parent = out[j.parent]
                rho, theta, rho_dot, theta_dot = self._node_motion(j.parent, j.parent_node, deformed)
                C_node = parent.C @ (ca.SX.eye(3) + skew(theta))
                C = C_node @ ca.SX(ca.DM(np.array(j.orientation)))
                w = parent.w + parent.C @ theta_dot
                for axis, coord in zip(j.axes, self.joint_coords[j.name]):
                    w = w + C @ ca.SX(ca.DM(axis)) * coord.u
                    C = C @ axis_angle(axis, coord.q)
                r = parent.r + parent.C @ rho
                v = parent.v + ca.cross(parent.w, parent.C @ rho) + parent.C @ rho_dot
                out[j.child] = Frame(r, C, v, w)
        return out

    def _node_motion(self, body_name: str, node: str, deformed: bool):
        """Node position and small rotation in the body frame, and their rates."""
        body = self.craft.body(body_name)
        if isinstance(body, RigidBody):
            zero = ca.SX.zeros(3)
            return ca.SX(ca.DM(body.node_position(node))), zero, zero, zero
        md = body.modal
        k = md.node_index(node)
        eta, eta_dot = self.eta[body_name], self.eta_dot[body_name]
        phi, psi = ca.DM(md.node_translation[k]), ca.DM(md.node_rotation[k])
        rho = ca.SX(ca.DM(md.node_positions[k]))
        if deformed:
            rho = rho + phi @ eta
            theta = psi @ eta
        else:
            theta = ca.SX.zeros(3)
        return rho, theta, phi @ eta_dot, psi @ eta_dot

    def node_velocity(self, frames, body_name: str, node: str):
        f = frames[body_name]
        rho, _, rho_dot, _ = self._node_motion(body_name, node, self.craft.second_order_terms)
        return f.v + ca.cross(f.w, f.C @ rho) + f.C @ rho_dot

    # ---- energy ----------------------------------------------------------------
    def kinetic_energy(self, frames) -> ca.SX:
        T = 0
        for body in (self.craft.bus, *self.craft.rigid_bodies):
            f = frames[body.name]
            m, c, J = self._mass_props(body)
            v_cm = f.v + ca.cross(f.w, f.C @ c)
            J_bus = f.C @ J @ f.C.T
            T += 0.5 * m * ca.dot(v_cm, v_cm) + 0.5 * ca.dot(f.w, J_bus @ f.w)
        for fb in self.craft.flexible_bodies:
            T += self._flexible_energy(fb, frames[fb.name])
        for wh in self.craft.wheels:
            a = ca.DM(wh.axis)
            js = self.p.scalar(f"{wh.name}.spin_inertia", "kg m^2", wh.spin_inertia)
            jt = self.p.scalar(f"{wh.name}.transverse_inertia", "kg m^2", wh.transverse_inertia)
            w_axial = ca.dot(a, self.w)
            T += 0.5 * js * (w_axial + self.wheel_speed[wh.name]) ** 2 + 0.5 * jt * (ca.dot(self.w, self.w) - w_axial**2)
        return T

    def _flexible_energy(self, fb: FlexibleBody, f: Frame) -> ca.SX:
        md = fb.modal
        eta_dot = self.eta_dot[fb.name]
        v = f.C.T @ f.v
        w = f.C.T @ f.w
        S = ca.DM(md.first_moment)
        J = ca.DM(md.inertia)
        H = ca.SX(ca.DM(md.rotation_participation))
        P = ca.DM(md.translation_participation)
        S_eta = ca.SX(S)
        if self.craft.second_order_terms:
            eta = self.eta[fb.name]
            so = md.second_order
            S_eta = S_eta + P @ eta
            J = ca.SX(J)
            for k in range(md.n_modes):
                a_k = ca.DM(so.a[k])
                J = J + eta[k] * (a_k + a_k.T)
                H = H + eta[k] * ca.DM(so.c[k])
                for l in range(md.n_modes):
                    J = J + eta[k] * eta[l] * ca.DM(so.b[k, l])
        m = md.mass
        return 0.5 * (
            m * ca.dot(v, v)
            + 2 * ca.dot(v, ca.cross(w, S_eta))
            + 2 * ca.dot(v, P @ eta_dot)
            + ca.dot(w, J @ w)
            + 2 * ca.dot(w, H @ eta_dot)
            + ca.dot(eta_dot, eta_dot)
        )


def build(craft: Spacecraft, t: ca.SX, x: SymbolTable, u: SymbolTable, p: SymbolTable) -> Mechanics:
    """Equations of motion, outputs and plant inputs of ``craft`` (symbols added to x, u, p)."""
    b = _Builder(craft, t, x, u, p)
    b.declare_states()
    frames = b.frames(deformed=craft.second_order_terms)
    T = b.kinetic_energy(frames)

    free = [c for c in b.coords if not c.prescribed]
    pres = [c for c in b.coords if c.prescribed]
    wheels = [b.wheel_speed[wh.name] for wh in craft.wheels]
    u_free = ca.vertcat(b.v, b.w, *[c.u for c in free], *wheels)
    u_all = ca.vertcat(u_free, *[c.u for c in pres])
    q_all = ca.vertcat(*[c.q for c in b.coords]) if b.coords else ca.SX(0, 1)
    qd_all = ca.vertcat(*[c.u for c in b.coords]) if b.coords else ca.SX(0, 1)
    nf, n = u_free.shape[0], u_all.shape[0]

    mom = ca.gradient(T, u_all)
    M = ca.jacobian(mom, u_all)
    bias = ca.jtimes(mom, q_all, qd_all) if b.coords else ca.SX.zeros(n)
    p_v, p_w = mom[0:3], mom[3:6]
    bias = bias + ca.vertcat(ca.cross(b.w, p_v), ca.cross(b.w, p_w) + ca.cross(b.v, p_v), ca.SX.zeros(n - 6))
    # the speed of coordinate k sits in row rows[k] of u_all
    rows, i_free, i_pres = [], 6, nf
    for c in b.coords:
        rows.append(i_pres if c.prescribed else i_free)
        i_pres, i_free = i_pres + c.prescribed, i_free + (not c.prescribed)
    if b.coords:
        dT_dq = ca.gradient(T, q_all)
        for k, r in enumerate(rows):
            bias[r] -= dT_dq[k]

    Q, V, plant_inputs, joint_torque_out = _generalized_forces(b, frames, u_all, rows, len(free))

    udot_pres = ca.vertcat(*[c.profile[2] for c in pres]) if pres else ca.SX(0, 1)
    Mff, Mfp = M[:nf, :nf], M[:nf, nf:]
    udot_free = _solve_structured(craft, Mff, (Q - bias)[:nf] - Mfp @ udot_pres)
    enforcing = (M @ ca.vertcat(udot_free, udot_pres) + bias - Q)[nf:]
    if pres:
        sym = ca.vertcat(*[c.q for c in pres], *[c.u for c in pres])
        val = ca.vertcat(*[c.profile[0] for c in pres], *[c.profile[1] for c in pres])
        udot_free, enforcing, mom, T, V, Mff = ca.substitute([udot_free, enforcing, mom, T, V, Mff], [sym], [val])
        for c in pres:
            c.q, c.u = c.profile[0], c.profile[1]

    C_ib = quat_to_dcm(b.quat)
    # state derivative in declaration order: r, q, v, w, (eta, eta_dot)*, joints, wheels
    deriv = {"bus.position": C_ib @ b.v, "bus.quaternion": quat_rate(b.quat, b.w),
             "bus.velocity": udot_free[0:3], "bus.rate": udot_free[3:6]}
    k = 6
    for fb in craft.flexible_bodies:
        n = fb.modal.n_modes
        deriv[f"{fb.name}.eta"] = b.eta_dot[fb.name]
        deriv[f"{fb.name}.eta_dot"] = udot_free[k:k + n]
        k += n
    for j in craft.joints:
        for i, c in enumerate(b.joint_coords[j.name]):
            if c.prescribed:
                continue
            deriv[f"{j.name}.axis{i}.angle"] = c.u
            deriv[f"{j.name}.axis{i}.rate"] = udot_free[k]
            k += 1
    for wh in craft.wheels:
        deriv[f"{wh.name}.speed"] = udot_free[k]
        k += 1
    deriv.update(b.extra_derivs)
    xdot = ca.vertcat(*[deriv[s.label] for s in x.signals])

    # ---- outputs ---------------------------------------------------------------
    out = b.outputs
    out.append(("bus.attitude", dcm_to_euler321(C_ib), "rad"))
    out.append(("bus.rate", b.w, "rad/s"))
    out.append(("bus.position", b.r, "m"))
    out.append(("bus.velocity_inertial", C_ib @ b.v, "m/s"))
    out.append(("bus.quaternion", b.quat / ca.norm_2(b.quat), "1"))
    out.append(("system.linear_momentum", C_ib @ mom[0:3], "N s"))
    out.append(("system.angular_momentum", C_ib @ mom[3:6] + ca.cross(b.r, C_ib @ mom[0:3]), "N m s"))
    out.append(("system.energy", T + V, "J"))
    for fb in craft.flexible_bodies:
        out.append((f"{fb.name}.eta", b.eta[fb.name], "m kg^0.5"))
    i_enf = 0
    for j in craft.joints:
        if not j.axes:
            continue
        cs = b.joint_coords[j.name]
        out.append((f"{j.name}.angle", ca.vertcat(*[c.q for c in cs]), "rad"))
        out.append((f"{j.name}.rate", ca.vertcat(*[c.u for c in cs]), "rad/s"))
        torques = []
        for i, c in enumerate(cs):
            if c.prescribed:
                torques.append(enforcing[i_enf])
                i_enf += 1
            else:
                torques.append(joint_torque_out[(j.name, i)])
        out.append((f"{j.name}.torque", ca.vertcat(*torques), "N m"))
    for wh in craft.wheels:
        out.append((f"{wh.name}.speed", b.wheel_speed[wh.name], "rad/s"))
    frames_true = b.frames(deformed=True)
    for ins in craft.instruments:
        C = frames_true[ins.body].C
        if ins.node:
            C = C @ (ca.SX.eye(3) + skew(b._node_motion(ins.body, ins.node, deformed=True)[1]))
        out.append((f"{ins.name}.los", C_ib @ C @ ca.DM(ins.boresight), "1"))
    return Mechanics(xdot=xdot, outputs=out, plant_inputs=plant_inputs, mass_matrix=Mff, breakpoints=b.breakpoints)


def _generalized_forces(b: _Builder, frames, u_all, rows, n_free_coords):
    """Generalised forces Q (on u_all), potential energy V, plant inputs, joint torques."""
    craft, p, u = b.craft, b.p, b.u
    n = u_all.shape[0]
    Q = ca.SX.zeros(n)
    V = ca.SX(0)
    plant_inputs: dict[str, tuple[ca.SX, str]] = {}
    joint_torque: dict[tuple[str, int], ca.SX] = {}
    b.extra_derivs = {}

    def new_input(label, size, unit):
        sym = u.add(label, size, unit)
        plant_inputs[label] = (sym, unit)
        return sym

    force = new_input("bus.force", 3, "N")
    torque = new_input("bus.torque", 3, "N m")
    Q[0:3] += force
    Q[3:6] += torque
    k = 0
    for fb in craft.flexible_bodies:
        md = fb.modal
        for i in range(md.n_modes):
            f_i = p.scalar(f"{fb.name}.frequency[{i}]", "Hz", md.frequency[i])
            z_i = p.scalar(f"{fb.name}.damping[{i}]", "1", md.damping[i])
            w_i = TWO_PI * f_i
            eta, eta_dot = b.eta[fb.name][i], b.eta_dot[fb.name][i]
            Q[rows[k]] += -w_i**2 * eta - 2 * z_i * w_i * eta_dot
            V += 0.5 * w_i**2 * eta**2
            k += 1
    for j in craft.joints:
        for i, (drive, c) in enumerate(zip(j.drives, b.joint_coords[j.name])):
            lab = f"{j.name}.axis{i}"
            r = rows[k]
            k += 1
            if drive.kind == "kinematic":
                continue
            if drive.kind == "free":
                tau = new_input(f"{lab}.torque", 1, "N m")
            else:
                N = p.scalar(f"{lab}.gear_ratio", "1", drive.gear_ratio)
                kd = p.scalar(f"{lab}.stiffness", "N m/rad", drive.stiffness)
                cd = p.scalar(f"{lab}.damping", "N m s/rad", drive.damping)
                res = p.scalar(f"{lab}.residual_compliance", "rad/(N m)", drive.residual_compliance)
                motor = b.x.scalar(f"{lab}.motor_angle", "rad")
                motor_rate = new_input(f"{lab}.motor_rate", 1, "rad/s")
                b.extra_derivs[f"{lab}.motor_angle"] = motor_rate
                k_eff = kd / (1 + kd * res)
                twist = motor / N - c.q
                tau = k_eff * twist + cd * (motor_rate / N - c.u)
                V += 0.5 * k_eff * twist**2
            Q[r] += tau
            joint_torque[(j.name, i)] = tau
    for i, wh in enumerate(craft.wheels):
        cmd = new_input(f"{wh.name}.torque", 1, "N m")
        tau = ca.fmin(ca.fmax(cmd, -wh.max_torque), wh.max_torque) if math.isfinite(wh.max_torque) else cmd
        if math.isfinite(wh.max_speed):
            speed = b.wheel_speed[wh.name]
            tau = ca.if_else(ca.logic_and(ca.fabs(speed) >= wh.max_speed, tau * speed > 0), 0, tau)
        Q[6 + n_free_coords + i] += tau
    for th in craft.thrusters:
        cmd = new_input(f"{th.name}.thrust", 1, "N")
        thrust = ca.fmin(ca.fmax(cmd, 0), th.max_force) if math.isfinite(th.max_force) else ca.fmax(cmd, 0)
        f = frames[th.body]
        F_bus = f.C @ ca.DM(th.direction) * thrust
        v_node = b.node_velocity(frames, th.body, th.node)
        Q += ca.jacobian(v_node, u_all).T @ F_bus
    return Q, V, plant_inputs, joint_torque


def _solve_structured(craft: Spacecraft, M, rhs) -> ca.SX:
    """Solve M a = rhs by eliminating the identity modal blocks of unloaded flexible bodies."""
    n = M.shape[0]
    parents = {j.parent for j in craft.joints}
    leaf = []
    k = 6
    for fb in craft.flexible_bodies:
        m = fb.modal.n_modes
        if fb.name not in parents:
            leaf.extend(range(k, k + m))
        k += m
    core = [i for i in range(n) if i not in set(leaf)]
    if not leaf:
        R = ca.chol(M)
        return ca.solve(R, ca.solve(R.T, rhs))
    M_cc, M_cl, M_lc = M[core, core], M[core, leaf], M[leaf, core]
    S = M_cc - M_cl @ M_lc  # Schur complement, M_ll = I
    b_c, b_l = rhs[core], rhs[leaf]
    R = ca.chol(S)
    a_c = ca.solve(R, ca.solve(R.T, b_c - M_cl @ b_l))
    a_l = b_l - M_lc @ a_c
    a = ca.SX.zeros(n)
    a[core] = a_c
    a[leaf] = a_l
    return a
