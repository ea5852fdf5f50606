"""Sensor models of the synthetic flight: IMU (errors, readout noise, random walk, carry-over
quantisation) and MEADS (per-port time tags, transducer errors, noise).

IMU [choice, spec/synthetic_flight.md]: Table 2.3's "noise (3 sigma)" is the spread of the
individual 200 Hz samples, produced by white *readout* noise on the accumulated increments
(so it does not integrate into a random walk), plus a small genuine random walk. The sensor
accumulates the true increments and reports whole quanta, carrying the remainder (method.md §3).
The 15 error parameters enter through the exact inverse of the reconstruction's correction
a = (I + diag(s) + [phi x]) a_meas + b.
"""

from __future__ import annotations

import math

import numpy as np


def error_matrix(scale, phi):
    """I + diag(s) + [phi x] (3x3)."""
    s, p = np.asarray(scale, float), np.asarray(phi, float)
    return np.eye(3) + np.diag(s) + np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])


def corrupt(true, bias, scale, phi):
    """Measured = (I + diag(s) + [phi x])^-1 (true - b): the inverse of method.md §3's correction."""
    M = error_matrix(scale, phi)
    return np.linalg.solve(M, (np.asarray(true) - bias).T).T


def integrating_sensor(rate, dt, rng, *, readout_sigma, random_walk_sigma, quantum):
    """Samples (n, 3) an integrating sensor reports for true interval-average ``rate`` (n, 3).

    Cumulative increments C_k = sum rate_j dt; reported cumulative R_k = C_k + n_k + W_k with
    readout noise n_k ~ N(0, readout_sigma) and random walk W_k (increments N(0, rw sqrt(dt)));
    quantised with carry-over Q_k = quantum round(R_k / quantum); sample_k = (Q_k - Q_{k-1}) / dt.
    Any of the three may be zero (off).
    """
    n = rate.shape[0]
    cum = np.cumsum(rate * dt, axis=0)
    if readout_sigma > 0:
        cum = cum + rng.normal(0.0, readout_sigma, (n, 3))
    if random_walk_sigma > 0:
        cum = cum + np.cumsum(rng.normal(0.0, random_walk_sigma * math.sqrt(dt), (n, 3)), axis=0)
    if quantum > 0:
        cum = quantum * np.round(cum / quantum)
    return np.diff(cum, axis=0, prepend=np.zeros((1, 3))) / dt


def transducer(p_true, a, b, c, rng, noise_sigma):
    """Measured port pressures a + b P + c P^2 + noise (per port: a, b, c shaped (port, 1))."""
    p = a + b * p_true + c * p_true**2
    if noise_sigma > 0:
        p = p + rng.normal(0.0, noise_sigma, p_true.shape)
    return p
