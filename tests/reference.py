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


def dc_motor_f(
    x, u, current_decay, current_coupling, current_drive, speed_decay, speed_coupling, load
):  # fmt: skip
    """Korda & Mezić's scaled DC motor (`dyn_motor_scaled.m`)."""
    return np.stack(
        [
            current_drive - current_decay * x[..., 0] - current_coupling * x[..., 1] * u[..., 0],
            -load - speed_decay * x[..., 1] + speed_coupling * x[..., 0] * u[..., 0],
        ],
        axis=-1,
    )


REFERENCE_F = {
    "pendulum": pendulum_f,
    "van_der_pol": van_der_pol_f,
    "duffing": duffing_f,
    "cart_pole": cart_pole_f,
    "dc_motor": dc_motor_f,
}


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


# --- Koopman models, written from the model-file format in docs/models.md -------------------
def _act(name, x):
    if name == "tanh":
        return np.tanh(x)
    if name == "relu":
        return np.maximum(x, 0.0)
    if name == "elu":
        return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))
    if name == "selu":
        return 1.0507009873554805 * np.where(x > 0, x, 1.6732632423543772 * np.expm1(np.minimum(x, 0.0)))
    return x


def _mlp(layers, activation, x):
    for i, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if i < len(layers) - 1:
            x = _act(activation, x)
    return x


def lift(model, x):
    if model.kind == "linear":
        return x.copy()
    enc = lambda v: _mlp(model.encoder, model.activation, (v - model.norm_mean) / model.norm_std)  # noqa: E731
    psi = enc(x) - enc(model.x_eq[None, :])
    return np.concatenate([x - model.x_eq, psi], axis=1) if model.kind == "rldk" else psi


def project(model, z):
    if model.kind == "autoencoder":
        return _mlp(model.decoder, model.activation, z) * model.norm_std + model.norm_mean
    return z[:, : model.n_states] + model.x_eq


def random_model(kind="rldk", activation="tanh", hidden=(16, 16), n_observables=5, seed=0, n=2, m=1):
    """A model with fixed random weights, a nonzero equilibrium and a non-trivial normalisation."""
    from koopfast import KoopmanModel

    rng = np.random.default_rng(seed)

    def layers(sizes):
        return [(rng.normal(size=(b, a)) / np.sqrt(a), 0.1 * rng.normal(size=b)) for a, b in zip(sizes[:-1], sizes[1:])]

    p = {"rldk": n + n_observables, "autoencoder": n_observables, "linear": n}[kind]
    encoder = [] if kind == "linear" else layers([n, *hidden, n_observables])
    decoder = layers([n_observables, *reversed(hidden), n]) if kind == "autoencoder" else []
    K = 0.97 * np.eye(p) + 0.01 * rng.normal(size=(p, p))
    B = 0.05 * rng.normal(size=(p, m))
    x_eq = np.linspace(-0.2, 0.1, n)
    return KoopmanModel(
        kind, n, m, 0.01, K, B, x_eq, np.linspace(0, 0.1, n), np.linspace(1.5, 2.0, n), activation, encoder, decoder
    )


def koopman_rollout(model, x0, u, correct=True):
    """Plain numpy loop: states (batch, n_steps + 1, n) and propagated lifted states."""
    xs, zs = [x0], []
    z = lift(model, x0)
    zs.append(z)
    for k in range(u.shape[1]):
        z = z @ model.K.T + u[:, k] @ model.B.T + model.c
        zs.append(z)
        xs.append(project(model, z))
        if correct:
            z = lift(model, xs[-1])
    return np.stack(xs, 1), np.stack(zs, 1)


def closed_loop(model, gain, x0, n_steps, f=None, dt=None, x_ref=None, u_ref=None, u_max=np.inf, correct=False):
    """u = clip(u_ref − G (Φ(x) − Φ(x_ref))): on the true plant `f` (numpy RK4) or, if f is None, on
    the model (pure lifted unless `correct`). Returns states and inputs."""
    n, m = model.n_states, model.n_inputs
    x_ref = np.zeros(n) if x_ref is None else np.asarray(x_ref, float)
    u_ref = np.zeros(m) if u_ref is None else np.asarray(u_ref, float)
    z_ref = lift(model, x_ref[None, :])[0]
    x, z = x0.copy(), lift(model, x0)
    xs, us = [x0], []
    for _ in range(n_steps):
        zf = lift(model, x) if f is not None else z
        u = np.clip(u_ref - (zf - z_ref) @ gain.T, -u_max, u_max)
        us.append(u)
        if f is not None:
            x = rk4(f, x, u[:, None, :], dt)[:, 1]
        else:
            z = z @ model.K.T + u @ model.B.T + model.c
            x = project(model, z)
            if correct:
                z = lift(model, x)
        xs.append(x)
    return np.stack(xs, 1), np.stack(us, 1)


def pair_normal_equations(model, dataset):
    """The centred E[w wᵀ] and E[w Φ(x⁺)ᵀ] and the means of w = [Φ(x); u] and Φ(x⁺), from the
    one-step pairs copied out (`Dataset.pairs`)."""
    xs, us, xn = dataset.pairs()
    w, target = np.concatenate([model.lift(xs), us], axis=1), model.lift(xn)
    w_mean, next_mean = w.mean(axis=0), target.mean(axis=0)
    w, target = w - w_mean, target - next_mean
    return w.T @ w / len(w), w.T @ target / len(w), w_mean, next_mean
