"""An independent Euler-angle formulation of the paper's simplified model (2).

    m p'' - m g = -u R(eta) e3                       (2a)
    M(eta) eta'' + C(eta, eta') eta' = Q(eta)^T tau   (2b)

with M = Q^T I Q and C = Q^T S(Q eta') I Q + Q^T I Q'.  Written directly from the
paper with numpy matrices, sharing no code with the quaternion physics or the
controllers, so that they can be cross-checked against it.
"""

import numpy as np


def rot(eta):
    phi, th, psi = eta
    cx, sx = np.cos(phi), np.sin(phi)
    cy, sy = np.cos(th), np.sin(th)
    cz, sz = np.cos(psi), np.sin(psi)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def q_matrix(eta):
    """omega_body = Q(eta) eta' for roll-pitch-yaw angles."""
    phi, th, _ = eta
    return np.array(
        [
            [1.0, 0.0, -np.sin(th)],
            [0.0, np.cos(phi), np.sin(phi) * np.cos(th)],
            [0.0, -np.sin(phi), np.cos(phi) * np.cos(th)],
        ]
    )


def q_dot(eta, deta):
    phi, th, _ = eta
    dphi, dth, _ = deta
    return np.array(
        [
            [0.0, 0.0, -np.cos(th) * dth],
            [0.0, -np.sin(phi) * dphi, np.cos(phi) * np.cos(th) * dphi - np.sin(phi) * np.sin(th) * dth],
            [0.0, -np.cos(phi) * dphi, -np.sin(phi) * np.cos(th) * dphi - np.cos(phi) * np.sin(th) * dth],
        ]
    )


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def eta_ddot(eta, deta, tau_body, inertia):
    """eta'' from (2b) for a full 3x3 inertia matrix."""
    q = q_matrix(eta)
    qd = q_dot(eta, deta)
    m = q.T @ inertia @ q
    c = q.T @ skew(q @ deta) @ inertia @ q + q.T @ inertia @ qd
    return np.linalg.solve(m, q.T @ np.asarray(tau_body) - c @ deta)


def p_ddot(eta, thrust, mass, g):
    """p'' from (2a), NED."""
    return np.array([0.0, 0.0, g]) - thrust / mass * rot(eta) @ np.array([0.0, 0.0, 1.0])
