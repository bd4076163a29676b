"""Unsteady thin-aerofoil aerodynamics of a typical section with a trailing-edge flap.

Theodorsen's (1935) potential-flow forces on a flat plate that plunges (h), pitches about
the elastic axis (alpha) and deflects a flap hinged at x = c_h b (beta), with the
circulatory part's wake memory represented by R.T. Jones' two-term approximation of the
Wagner function instead of Theodorsen's C(k). The wake convolution becomes six first-order
lag states, which turns the forces into the time-domain matrices of

    rho B y'' + rho U D y' + rho U^2 F y + rho U^3 W w = -(generalised aerodynamic force)
    w' = W1 y + U W2 w

Conventions (Theodorsen's): y = [h, alpha, beta]; h plunge, positive DOWN (m); alpha pitch,
positive nose-UP (rad); beta flap angle relative to the main wing, positive trailing edge
DOWN (rad). Chordwise positions are in semi-chords from mid-chord, positive aft
(x_bar = (x - c/2)/(c/2), leading edge -1, trailing edge +1): a = elastic axis, c_h = hinge.
The generalised forces are work-conjugate to y: a force positive down (N), a moment about
the elastic axis positive nose-up (N m) and a hinge moment positive flap-down (N m), all per
unit span. The derivation is written out in docs/cases.md (section Pitch-plunge-flap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# R.T. Jones' approximation of the Wagner function, Phi(s) = 1 - psi1 e^(-eps1 s) - psi2 e^(-eps2 s),
# s = U t / b the distance travelled in semi-chords.
WAGNER_JONES: tuple[float, float, float, float] = (0.165, 0.335, 0.0455, 0.3)


def theodorsen_coefficients(c_h: float, a: float) -> dict[str, float]:
    """Theodorsen's geometric coefficients T1..T14 for hinge c_h and elastic axis a (semi-chords).

    Each is a pure number; they vanish (except T14) as the flap shrinks to nothing (c_h -> 1).
    """
    if not -1.0 <= c_h <= 1.0:
        raise ValueError(f"hinge position c_h must lie on the chord, [-1, 1], got {c_h!r}")
    c = float(c_h)
    r = np.sqrt(1.0 - c * c)  # sin of the hinge's Glauert angle
    ac = np.arccos(c)  # pi - Glauert angle of the hinge
    T = {}
    T["T1"] = -r * (2.0 + c * c) / 3.0 + c * ac
    T["T2"] = c * (1.0 - c * c) - r * (1.0 + c * c) * ac + c * ac * ac
    T["T3"] = (
        -(0.125 + c * c) * ac * ac
        + 0.25 * c * r * ac * (7.0 + 2.0 * c * c)
        - 0.125 * (1.0 - c * c) * (5.0 * c * c + 4.0)
    )
    T["T4"] = -ac + c * r
    T["T5"] = -(1.0 - c * c) - ac * ac + 2.0 * c * r * ac
    T["T6"] = T["T2"]
    T["T7"] = -(0.125 + c * c) * ac + 0.125 * c * r * (7.0 + 2.0 * c * c)
    T["T8"] = -r * (2.0 * c * c + 1.0) / 3.0 + c * ac
    T["T9"] = 0.5 * (r**3 / 3.0 + a * T["T4"])
    T["T10"] = r + ac
    T["T11"] = ac * (1.0 - 2.0 * c) + r * (2.0 - c)
    T["T12"] = r * (2.0 + c) - ac * (2.0 * c + 1.0)
    T["T13"] = 0.5 * (-T["T7"] - (c - a) * T["T1"])
    T["T14"] = 1.0 / 16.0 + 0.5 * a * c
    return {k: float(v) for k, v in T.items()}


@dataclass(frozen=True)
class AeroMatrices:
    """Aerodynamic matrices (per unit span) of the model in the module docstring.

    B  (3, 3)  apparent mass; rows/cols [h, alpha, beta]: entries m^2 (h-h), m^3 (h-angle), m^4 (angle-angle)
    D  (3, 3)  aerodynamic damping per rho U: m (h-h), m^2, m^3
    F  (3, 3)  aerodynamic stiffness per rho U^2 (column h is zero: plunge carries no steady load)
    W  (3, 6)  lag-state coupling per rho U^3
    W1 (6, 3)  lag-state input (ones), W2 (6, 6) lag-state decay per U, 1/m (diagonal, -eps_i / b)
    Lag states w = [h_1, h_2, alpha_1, alpha_2, beta_1, beta_2],
    w_(j,i)(t) = int_0^t exp(-eps_i U (t - tau) / b) y_j(tau) d tau.
    """

    B: np.ndarray
    D: np.ndarray
    F: np.ndarray
    W: np.ndarray
    W1: np.ndarray
    W2: np.ndarray


def aero_matrices(
    b: float, a: float, c_h: float, wagner: tuple[float, float, float, float] = WAGNER_JONES
) -> AeroMatrices:
    """Build B, D, F, W, W1, W2 for semi-chord b (m), elastic axis a and hinge c_h (semi-chords)."""
    T = theodorsen_coefficients(c_h, a)
    T1, T3, T4, T5, T7, T8, T9, T10, T11, T12, T13 = (
        T[k] for k in ("T1", "T3", "T4", "T5", "T7", "T8", "T9", "T10", "T11", "T12", "T13")
    )
    psi = np.array(wagner[:2], dtype=np.float64)
    eps = np.array(wagner[2:], dtype=np.float64) / b  # decay rates per metre travelled
    phi0 = 1.0 - psi.sum()  # Wagner function at s = 0 (0.5 for Jones' coefficients)
    pi = np.pi

    # Non-circulatory (apparent-mass) forces, Theodorsen's terms outside C(k).
    B = b**2 * np.array(
        [
            [pi, -pi * a * b, -T1 * b],
            [-pi * a * b, pi * b**2 * (0.125 + a * a), -(T7 + (c_h - a) * T1) * b**2],
            [-T1 * b, 2.0 * T13 * b**2, -T3 * b**2 / pi],
        ]
    )
    D_nc = b**2 * np.array(
        [
            [0.0, pi, -T4],
            [0.0, pi * (0.5 - a) * b, (T1 - T8 - (c_h - a) * T4 + 0.5 * T11) * b],
            [0.0, (-2.0 * T9 - T1 + T4 * (a - 0.5)) * b, -T4 * T11 * b / (2.0 * pi)],
        ]
    )
    F_nc = b**2 * np.array([[0.0, 0.0, 0.0], [0.0, 0.0, T4 + T10], [0.0, 0.0, (T5 - T4 * T10) / pi]])

    # Circulatory lift L_c = 2 pi rho U b Q_eff (positive up), acting on the three DOFs through
    # g: force down = -L, moment about the elastic axis = b (a + 1/2) L, hinge moment = -b T12 / (2 pi) L.
    # Downwash at the three-quarter chord: Q = U q_s . y + q_d . y'.
    g = np.array([-1.0, b * (a + 0.5), -b * T12 / (2.0 * pi)])
    q_s = np.array([0.0, 1.0, T10 / pi])
    q_d = np.array([1.0, b * (0.5 - a), b * T11 / (2.0 * pi)])
    # Duhamel with Phi: Q_eff = phi0 Q + sum_i psi_i eps_i U int exp(-eps_i U (t - tau)) Q dtau, and
    # int exp(..) y' = y - eps_i U w_i, so Q_eff = phi0 (U q_s.y + q_d.y') + sum_i psi_i eps_i U
    # [q_d.y + U (q_s - eps_i q_d).w_i]. The force on the right-hand side is g L_c; moved to the left:
    D_c = -2.0 * pi * b * phi0 * np.outer(g, q_d)
    F_c = -2.0 * pi * b * np.outer(g, phi0 * q_s + (psi * eps).sum() * q_d)
    W = np.zeros((3, 6))
    for i in range(2):
        W[:, i::2] = -2.0 * pi * b * psi[i] * eps[i] * np.outer(g, q_s - eps[i] * q_d)
    W1 = np.zeros((6, 3))
    for j in range(3):
        W1[2 * j : 2 * j + 2, j] = 1.0
    W2 = np.diag(-np.tile(eps, 3))
    return AeroMatrices(B=B, D=D_nc + D_c, F=F_nc + F_c, W=W, W1=W1, W2=W2)


def quasi_steady_stiffness(aero: AeroMatrices) -> np.ndarray:
    """Steady aerodynamic stiffness per rho U^2 (3, 3): F with the lag states at equilibrium.

    Setting w' = 0 gives w = -(U W2)^-1 W1 y, so rho U^3 W w = rho U^2 (-W W2^-1 W1) y.
    """
    return aero.F - aero.W @ np.linalg.solve(aero.W2, aero.W1)
