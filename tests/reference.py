"""Independent numpy references for the tests: the systems' right-hand sides and classical RK4,
written from the equations in the documentation, not from the Rust code."""

import numpy as np


def pendulum_f(x, u, g=9.81, length=5.0, damping=0.0):
    return np.stack([x[..., 1], -(g / length) * np.sin(x[..., 0]) - damping * x[..., 1] + u[..., 0]], axis=-1)


def van_der_pol_f(x, u, mu=1.0):
    return np.stack([x[..., 1], mu * (1 - x[..., 0] ** 2) * x[..., 1] - x[..., 0] + u[..., 0]], axis=-1)


def duffing_f(x, u, alpha=-1.0, beta=1.0, delta=0.3):
    return np.stack([x[..., 1], -delta * x[..., 1] - alpha * x[..., 0] - beta * x[..., 0] ** 3 + u[..., 0]], axis=-1)


def cart_pole_f(x, u, gravity=9.81, cart_mass=1.0, pole_mass=0.1, pole_length=0.5):
    total = cart_mass + pole_mass
    th, om = x[..., 2], x[..., 3]
    h = (u[..., 0] + pole_mass * pole_length * om**2 * np.sin(th)) / total
    th_acc = (gravity * np.sin(th) - np.cos(th) * h) / (pole_length * (4 / 3 - pole_mass * np.cos(th) ** 2 / total))
    p_acc = h - pole_mass * pole_length * th_acc * np.cos(th) / total
    return np.stack([x[..., 1], p_acc, om, th_acc], axis=-1)


REFERENCE_F = {"pendulum": pendulum_f, "van_der_pol": van_der_pol_f, "duffing": duffing_f, "cart_pole": cart_pole_f}


def rk4(f, x0, u, dt):
    """Classical RK4 with zero-order hold, vectorised over the batch: (batch, n_steps + 1, n)."""
    x = np.empty((x0.shape[0], u.shape[1] + 1, x0.shape[1]))
    x[:, 0] = x0
    for k in range(u.shape[1]):
        xk, uk = x[:, k], u[:, k]
        k1 = f(xk, uk)
        k2 = f(xk + dt / 2 * k1, uk)
        k3 = f(xk + dt / 2 * k2, uk)
        k4 = f(xk + dt * k3, uk)
        x[:, k + 1] = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x
