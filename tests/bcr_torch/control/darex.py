"""The DAREX collection of discrete-time Riccati benchmarks: the examples of P. Benner, A. J.
Laub and V. Mehrmann, "A collection of benchmark examples for the numerical solution of
algebraic Riccati equations II: discrete-time case", Tech. Report SPC 95_23, TU
Chemnitz-Zwickau, 1995 (numbered as there), written out as numpy arrays.

Each example is ``0 = A'XA - X - (A'XB + S)(R + B'XB)^-1 (B'XA + S') + Q``; ``exact`` is the
closed-form stabilising solution where the report gives one, else None. A cross term S is
folded in (``A - B R^-1 S'``, ``Q - S R^-1 S'``), which leaves X unchanged. Examples 3 and 4
(R singular) are left out: the solvers here need R positive definite.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Example:
    number: int
    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    exact: np.ndarray | None


def _fold_cross_term(A, B, Q, R, S):
    gain = np.linalg.solve(R, S.T)
    return A - B @ gain, Q - S @ gain


def example(number: int) -> Example:
    exact = None
    if number == 1:
        A = np.array([[4.0, 3.0], [-4.5, -3.5]])
        B = np.array([[1.0], [-1.0]])
        R = np.eye(1)
        Q = np.array([[9.0, 6.0], [6.0, 4.0]])
        exact = (1 + np.sqrt(5)) / 2 * Q
    elif number == 2:
        A = np.diag([0.9512, 0.9048])
        B = np.array([[4.877, 4.877], [-1.1895, 3.569]])
        R = np.diag([1 / 3, 3.0])
        Q = np.diag([0.005, 0.02])
    elif number == 5:
        A = np.array([[0.0, 1.0], [0.0, 0.0]])
        B = np.array([[0.0], [1.0]])
        R = np.eye(1)
        Q = np.array([[1.0, 2.0], [2.0, 4.0]])
        exact = np.array([[1.0, 2.0], [2.0, 2 + np.sqrt(5)]])
    elif number == 6:
        A = 0.998 * np.eye(4)
        A[0, 1], A[1, 0], A[2, 3], A[3, 2] = 0.067, -0.067, 0.153, -0.153
        B = np.array([[0.0033, 0.02], [0.1, -0.0007], [0.04, 0.0073], [-0.0028, 0.1]])
        R = np.eye(2)
        Q = np.array([[1.87, 0, 0, -0.244], [0, 0.744, 0.205, 0], [0, 0.205, 0.589, 0],
                      [-0.244, 0, 0, 1.048]])
    elif number == 7:
        A = np.array([[0.98475, -0.079903, 0.0009054, -0.0010765],
                      [0.041588, 0.99899, -0.035855, 0.012684],
                      [-0.54662, 0.044916, -0.32991, 0.19318],
                      [2.6624, -0.10045, -0.92455, -0.26325]])
        B = np.array([[0.0037112, 0.0007361], [-0.087051, 9.3411e-6],
                      [-1.19844, -4.1378e-4], [-3.1927, 9.2535e-4]])
        R = np.eye(2)
        Q = 0.01 * np.eye(4)
    elif number == 8:
        B = -np.triu(np.ones((4, 4))) + 2 * np.eye(4)
        R = np.eye(4)
        C = np.triu(np.ones((4, 4))) + np.diag([1.0, 1.0], 2)
        C[0, 3] += 3.0
        Q0 = np.array([[2, -1, 0, 0], [-1, 2, -1, 0], [0, -1, 2, 0], [0, 0, 0, 0.0]])
        Q = C.T @ Q0 @ C
        A = B @ np.array([[0.4, 0, 0, 0], [1, 0.6, 0, 0], [0, 1, 0.8, 0],
                          [0, 0, 0, -0.999982]]) @ C
    elif number == 9:
        A = 0.01 * np.array([[95.407, 1.9643, 0.3597, 0.0673, 0.019],
                             [40.849, 41.317, 16.084, 4.4679, 1.1971],
                             [12.217, 26.326, 36.149, 15.93, 12.383],
                             [4.1118, 12.858, 27.209, 21.442, 40.976],
                             [0.1305, 0.5808, 1.875, 3.6162, 94.28]])
        B = 0.01 * np.array([[0.0434, 2.6606, 3.753, 3.6076, 0.4617],
                             [-0.0122, -1.0453, -5.51, -6.6, -0.9148]]).T
        R = np.eye(2)
        Q = np.eye(5)
    elif number == 10:
        A = np.kron(np.eye(2), np.diag([1.0, 1.0], 1))
        B = np.zeros((6, 2))
        B[2, 0] = B[5, 1] = 1.0
        C = np.array([[1.0, 1, 0, 0, 0, 0], [0, 0, 0, 1, -1, 0]])
        D = np.array([[1.0, 0], [1, 0]])
        Q, R, S = C.T @ C, np.eye(2) + D.T @ D, C.T @ D
        A, Q = _fold_cross_term(A, B, Q, R, S)
    elif number == 11:
        A = 0.001 * np.array([
            [870.1, 135.0, 11.59, 0.5014, -37.22, 0.3484, 0.0, 4.242, 7.249],
            [76.55, 897.4, 12.72, 0.5504, -40.16, 0.3743, 0.0, 4.53, 7.499],
            [-127.2, 357.5, 817.0, 1.455, -102.8, 0.987, 0.0, 11.85, 18.72],
            [-363.5, 633.9, 74.91, 796.6, -273.5, 2.653, 0.0, 31.72, 48.82],
            [-960.0, 1645.9, -128.9, -5.597, 71.42, 7.108, 0.0, 84.52, 125.9],
            [-664.4, 112.96, -88.89, -3.854, 84.47, 13.6, 0.0, 144.3, 101.6],
            [-410.2, 693.0, -54.71, -2.371, 66.49, 12.49, 0.1063, 99.97, 69.67],
            [-179.9, 301.7, -23.93, -1.035, 60.59, 22.16, 0.0, 213.9, 35.54],
            [-345.1, 580.4, -45.96, -1.989, 105.6, 19.86, 0.0, 219.1, 215.2]])
        B = 0.0001 * np.array([
            [4.76, 0.879, 1.482, 3.892, 10.34, 7.203, 4.454, 1.971, 3.773],
            [-0.5701, -4.773, -13.12, -35.13, -92.75, -61.59, -36.83, -15.54, -30.28],
            [-83.68, -2.73, 8.876, 24.8, 66.8, 38.34, 20.29, 6.937, 14.69]]).T
        R = np.eye(3)
        C = np.zeros((2, 9))
        C[0, 0] = C[1, 4] = 1.0
        Q = C.T @ (50 * np.eye(2)) @ C
    elif number == 12:  # parameter d (default 1e6): badly scaled
        d = 1e6
        A = np.array([[0.0, d], [0.0, 0.0]])
        B = np.array([[0.0], [1.0]])
        R = np.eye(1)
        Q = np.eye(2)
        exact = np.array([[1.0, 0.0], [0.0, 1 + d * d]])
    elif number == 13:  # parameter d (default 1e6)
        d = 1e6
        U = np.eye(3) - (2 / 3) * np.ones((3, 3))
        A = U @ np.diag([0.0, 1.0, 3.0]) @ U
        B = np.eye(3)
        R = d * np.eye(3)
        Q = d * np.eye(3)
        exact = d * U @ np.diag([1.0, (1 + np.sqrt(5)) / 2, (9 + np.sqrt(85)) / 2]) @ U
    elif number == 14:  # parameters tau = 1e8, D = 1, K = 1, r = 0.25: nearly uncontrollable
        tau, D, K, r = 1e8, 1.0, 1.0, 0.25
        alpha, beta = 1 - D / tau, K * D / tau
        A = np.diag(np.ones(3), -1)
        A[0, 0] = alpha
        B = np.array([[beta], [0.0], [0.0], [0.0]])
        Q = np.diag([0.0, 0.0, 0.0, 1.0])
        R = np.array([[r]])
        dd = (r * tau / K / D) * tau / K / D
        prod = (alpha + 1) * (alpha - 1)
        exact = np.eye(4)
        exact[0, 0] = dd * prod / 2 + 0.5 + np.sqrt(0.25 * (dd * prod + 1) ** 2 + dd)
    elif number == 15:  # parameter n (default 100); r = 1
        n = 100
        A = np.diag(np.ones(n - 1), 1)
        B = np.zeros((n, 1))
        B[-1, 0] = 1.0
        Q = np.eye(n)
        R = np.eye(1)
        exact = np.diag(np.arange(1.0, n + 1))
    else:
        raise ValueError(f"DAREX example {number} is not in this collection")
    return Example(number, A, B, Q, R, exact)


NUMBERS = (1, 2, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)
