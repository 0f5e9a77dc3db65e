"""Torch models: RLDK (Φ(x) = [x; ψ(x) − ψ(x_eq)], no decoder; optionally fixed random Fourier
features after ψ) and the deep-Koopman autoencoder
baseline. Both expose the same interface — `lift(x)`, `project(z)`, buffers `K`, `B` — so training,
rollouts and evaluation treat them alike.

Both vanish at the equilibrium x_eq, so an LQR regulating z → 0 does not push there.

Rollout with per-step correction:  z ← K·lift(x̂) + B·u,  x̂ ← project(z).
Pure lifted rollout:               z ← K·z + B·u,         x̂ = project(z), z₀ = lift(x₀).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.linalg import block_diag
from torch import nn

from .._types import ArrayLike
from ..baselines import fourier_layer
from ..standardise import Standardisation

if TYPE_CHECKING:
    from ..data import Dataset
    from ..koopman_model import KoopmanModel

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "selu": nn.SELU, "elu": nn.ELU, "identity": nn.Identity}


def mlp(sizes: list[int], activation: str) -> nn.Sequential:
    """Linear layers with `activation` between them (none after the last), float64."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation: expected one of {sorted(ACTIVATIONS)}, got {activation!r}")
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1], dtype=torch.float64))
        if i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


@dataclass
class ModelConfig:
    """Architecture of a Koopman model.

    Parameters
    ----------
    n_states, n_inputs : int
        Sizes of x and u.
    kind : {"rldk", "autoencoder"}
        The model's form.
    hidden : list of int, optional
        Widths of the hidden layers (the decoder's reversed); None: RLDK [64, 64], the
        autoencoder [128, 128].
    activation : str
        Between the layers: "tanh", "relu", "elu", "selu" or "identity".
    n_observables : int
        Learned observables (RLDK: Φ has n_states + n_observables entries; autoencoder: the latent
        size).
    x_eq : list of float, optional
        The equilibrium Φ is centred on (default the data's origin).
    members : int
        RLDK: ψ is that many such MLPs side by side, ψ = [ψ_1; …; ψ_M], each trained on its own by
        `train_ensemble`; hidden and n_observables are per member.
    fourier_features : int
        RLDK, one member: that many fixed random Fourier features cos(w·x̃ + b) after ψ,
        w ~ N(0, I/ℓ²), b ~ U[0, 2π); they do not train.
    fourier_length_scale : float
        ℓ.
    fourier_seed : int
        The features' draw.
    """

    n_states: int = 2
    n_inputs: int = 1
    kind: str = "rldk"
    # None: the kind's own default (RLDK [64, 64]; the autoencoder [128, 128], chosen on validation).
    hidden: list[int] | None = None
    activation: str = "tanh"
    n_observables: int = 16
    x_eq: list[float] | None = None
    members: int = 1
    fourier_features: int = 0
    fourier_length_scale: float = 1.0
    fourier_seed: int = 0

    @classmethod
    def paper(cls, **overrides) -> ModelConfig:
        """The authors' network: 2→6, eight SELU layers of width 6, 2 observables."""
        return cls(**{"hidden": [6] * 8, "activation": "selu", "n_observables": 2, **overrides})

    def __post_init__(self) -> None:
        if self.hidden is None:
            self.hidden = [128, 128] if self.kind == "autoencoder" else [64, 64]

    @property
    def widths(self) -> list[int]:
        """The hidden widths (the kind's default filled in)."""
        assert self.hidden is not None  # set by __post_init__
        return self.hidden

    def to_dict(self) -> dict:
        return asdict(self)


class KoopmanNet(nn.Module):
    """Common parts of the torch models: input normalisation, K and B buffers, rollouts.

    Parameters
    ----------
    config : ModelConfig
        The architecture.
    """

    x_eq: torch.Tensor
    norm_mean: torch.Tensor
    norm_std: torch.Tensor
    K: torch.Tensor
    B: torch.Tensor
    c: torch.Tensor

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        n = config.n_states
        x_eq = (
            torch.zeros(n, dtype=torch.float64)
            if config.x_eq is None
            else torch.tensor(config.x_eq, dtype=torch.float64)
        )
        self.register_buffer("x_eq", x_eq)
        self.register_buffer("norm_mean", torch.zeros(n, dtype=torch.float64))
        self.register_buffer("norm_std", torch.ones(n, dtype=torch.float64))
        p = self.n_lifted
        self.register_buffer("K", torch.eye(p, dtype=torch.float64))
        self.register_buffer("B", torch.zeros(p, config.n_inputs, dtype=torch.float64))
        # The constant term of z⁺ = K z + B u + c: zero while training (the fits work in standardised
        # coordinates, `koopfast.standardise`); a model in the user's units has one.
        self.register_buffer("c", torch.zeros(p, dtype=torch.float64), persistent=False)
        # The standardised frame the network was trained in (`train_members`).
        self.frame: Standardisation | None = None

    @property
    def n_lifted(self) -> int:
        raise NotImplementedError

    @property
    def n_read_by_correction(self) -> int:
        """Leading rows of K that the stable refit leaves to plain least squares: the state rows a
        corrected rollout reads as they are (it re-lifts the rest away); none for the autoencoder,
        whose decoder reads every row."""
        raise NotImplementedError

    @property
    def n_projected(self) -> int:
        """Leading rows of z that `project` reads the state from."""
        raise NotImplementedError

    def set_normalisation(self, mean: ArrayLike, std: ArrayLike) -> None:
        self.norm_mean.copy_(torch.as_tensor(mean, dtype=torch.float64))
        self.norm_std.copy_(torch.as_tensor(std, dtype=torch.float64).clamp_min(1e-12))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.norm_mean) / self.norm_std

    def lift(self, x: torch.Tensor, offset: torch.Tensor | None = None) -> torch.Tensor:
        """Φ(x) for x (batch, n_states); `offset` is `lift_offset()` where the caller holds it."""
        raise NotImplementedError

    def lift_offset(self) -> torch.Tensor:
        """The network's output at x_eq, which `lift` subtracts so that Φ(x_eq) = 0. A rollout
        computes it once rather than at each of its re-lifts."""
        raise NotImplementedError

    def project(self, z: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def step(self, z: torch.Tensor, u: torch.Tensor, K=None, B=None) -> torch.Tensor:
        K = self.K if K is None else K
        B = self.B if B is None else B
        return z @ K.T + u @ B.T + self.c[: K.shape[0]]

    def rollout(self, x0: torch.Tensor, u: torch.Tensor, correct: bool = True, K=None, B=None) -> torch.Tensor:
        """States (batch, n_steps + 1, n_states): per-step correction (re-lift) or pure lifted."""
        xs, offset = [x0], self.lift_offset()
        z = self.lift(x0, offset)
        if correct:  # the re-lift discards the other rows of K z + B u: do not compute them
            rows = self.n_projected
            K, B = (self.K if K is None else K)[:rows], (self.B if B is None else B)[:rows]
        for k in range(u.shape[1]):
            z = self.step(z, u[:, k], K, B)
            x = self.project(z)
            xs.append(x)
            if correct:
                z = self.lift(x, offset)
        return torch.stack(xs, dim=1)


class MemberStack(nn.Module):
    """Several MLPs on the same input, outputs concatenated (one block-diagonal MLP)."""

    def __init__(self, members: list[nn.Sequential]):
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([m(x) for m in self.members], dim=-1)


class RLDK(KoopmanNet):
    """Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq); f(x̃) − f(x̃_eq)], x̃ the normalised state, ψ an MLP (the
    paper's Φ for x_eq = 0), f the fixed Fourier features if any; project(z) = z[:, :n_states] + x_eq.

    Parameters
    ----------
    config : ModelConfig
        An ``"rldk"`` architecture.

    Raises
    ------
    ValueError
        For members < 1, or fixed features on an ensemble.
    """

    fourier_weight: torch.Tensor
    fourier_bias: torch.Tensor

    def __init__(self, config: ModelConfig):
        if config.members < 1:
            raise ValueError(f"members: expected >= 1, got {config.members}")
        if config.fourier_features < 0:
            raise ValueError(f"fourier_features: expected >= 0, got {config.fourier_features}")
        if config.fourier_features and config.members != 1:
            raise ValueError("fourier_features: fixed features go with one network (members=1)")
        if not config.fourier_length_scale > 0:
            raise ValueError(f"fourier_length_scale: expected > 0, got {config.fourier_length_scale}")
        self.n_observables = config.n_observables * config.members
        super().__init__(config)
        if config.fourier_features:
            w, b = fourier_layer(
                config.n_states,
                config.fourier_features,
                config.fourier_length_scale,
                np.random.default_rng(config.fourier_seed),
            )
            self.register_buffer("fourier_weight", torch.from_numpy(w))
            self.register_buffer("fourier_bias", torch.from_numpy(b))
        sizes = [config.n_states, *config.widths, config.n_observables]
        self.psi: nn.Module = (
            mlp(sizes, config.activation)
            if config.members == 1
            else MemberStack([mlp(sizes, config.activation) for _ in range(config.members)])
        )

    @property
    def n_lifted(self) -> int:
        return self.config.n_states + self.n_observables + self.config.fourier_features

    @property
    def n_read_by_correction(self) -> int:
        return self.config.n_states

    @property
    def n_projected(self) -> int:
        return self.config.n_states

    def _observables(self, x_normalised: torch.Tensor) -> torch.Tensor:
        """[ψ(x̃); f(x̃)] without the equilibrium shift."""
        psi = self.psi(x_normalised)
        if not self.config.fourier_features:
            return psi
        return torch.cat([psi, torch.cos(x_normalised @ self.fourier_weight.T + self.fourier_bias)], dim=-1)

    def lift_offset(self) -> torch.Tensor:
        return self._observables(self.normalise(self.x_eq[None, :]))

    def lift(self, x: torch.Tensor, offset: torch.Tensor | None = None) -> torch.Tensor:
        observables = self._observables(self.normalise(x)) - (self.lift_offset() if offset is None else offset)
        return torch.cat([x - self.x_eq, observables], dim=-1)

    def project(self, z: torch.Tensor) -> torch.Tensor:
        return z[..., : self.config.n_states] + self.x_eq

    def rollout(self, x0: torch.Tensor, u: torch.Tensor, correct: bool = True, K=None, B=None) -> torch.Tensor:
        """`KoopmanNet.rollout`; the corrected one without forming the lifted state. A step is
        x⁺ = x_eq + K_x (x − x_eq) + K_ψ (ψ(x̃) − ψ(x̃_eq)) + K_f (f(x̃) − f(x̃_eq)) + B_x u with K_x, K_ψ,
        K_f, B_x the state rows of K, B. ψ's last layer W h + b enters only as K_ψ W h + K_ψ b, so it is
        folded into K_ψ W (n_states rows instead of n_observables): the same map, a smaller product."""
        layers = _last_layers(self)
        if not correct or layers is None:
            return super().rollout(x0, u, correct=correct, K=K, B=B)  # pure lifted, or a ψ of another shape
        n = self.config.n_states
        K = (self.K if K is None else K)[:n]
        B = (self.B if B is None else B)[:n]
        k_x, k_obs = K[:, :n], K[:, n:]
        # Everything that does not depend on x: the equilibrium, the offset, the last layers' biases.
        constant = self.x_eq + self.c[:n] - self.x_eq @ k_x.T - self.lift_offset()[0] @ k_obs.T
        heads, start = [], 0
        for body, last in layers:
            width = last.out_features
            k_member = k_obs[:, start : start + width]
            heads.append((body, k_member @ last.weight))
            constant = constant + k_member @ last.bias
            start += width
        k_fourier = k_obs[:, start:]
        x, xs = x0, [x0]
        for k in range(u.shape[1]):
            xn = self.normalise(x)
            x = x @ k_x.T + u[:, k] @ B.T + constant
            for body, weight in heads:
                x = x + body(xn) @ weight.T
            if self.config.fourier_features:
                x = x + torch.cos(xn @ self.fourier_weight.T + self.fourier_bias) @ k_fourier.T
            xs.append(x)
        return torch.stack(xs, dim=1)


class DeepKoopmanAE(KoopmanNet):
    """Autoencoder baseline (Lusch et al. style, with control): z = enc(x̃), x = dec(z) (de-normalised).

    The encoder is shifted so that enc(x_eq) = 0, like RLDK, so LQR regulates z → 0 at x_eq.

    Parameters
    ----------
    config : ModelConfig
        An ``"autoencoder"`` architecture.

    Raises
    ------
    ValueError
        For members other than 1 or fixed features.
    """

    def __init__(self, config: ModelConfig):
        if config.members != 1:
            raise ValueError(f"members: the autoencoder has one network, got members={config.members}")
        if config.fourier_features:
            raise ValueError("fourier_features: fixed features are an RLDK option, not the autoencoder's")
        self.latent = config.n_observables
        super().__init__(config)
        self.encoder = mlp([config.n_states, *config.widths, config.n_observables], config.activation)
        self.decoder = mlp([config.n_observables, *reversed(config.widths), config.n_states], config.activation)

    @property
    def n_lifted(self) -> int:
        return self.latent

    @property
    def n_read_by_correction(self) -> int:
        return 0

    @property
    def n_projected(self) -> int:
        return self.latent

    def lift_offset(self) -> torch.Tensor:
        return self.encoder(self.normalise(self.x_eq[None, :]))

    def lift(self, x: torch.Tensor, offset: torch.Tensor | None = None) -> torch.Tensor:
        return self.encoder(self.normalise(x)) - (self.lift_offset() if offset is None else offset)

    def project(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z) * self.norm_std + self.norm_mean


def stack_members(nets: Sequence[KoopmanNet]) -> RLDK:
    """One RLDK of ``len(nets)`` members whose ψ is the given networks' ψ side by side (copies of
    their weights; same normalisation and x_eq). K and B are the identity and zero: `refit` them.

    Parameters
    ----------
    nets : sequence of KoopmanNet
        Single-member RLDK networks of one configuration and normalisation.

    Returns
    -------
    RLDK

    Raises
    ------
    ValueError
        For no networks, or networks that differ.
    """
    rldk = [n for n in nets if isinstance(n, RLDK) and n.config.members == 1]
    if not nets or len(rldk) != len(nets):
        raise ValueError("nets: expected one or more single-member RLDK networks")
    first = rldk[0]
    if any(
        n.config != first.config
        or not torch.equal(n.norm_std, first.norm_std)
        or not torch.equal(n.norm_mean, first.norm_mean)
        for n in nets
    ):
        raise ValueError("nets: members must share their architecture and normalisation")
    merged = RLDK(ModelConfig(**{**first.config.to_dict(), "members": len(nets)})).to(first.K.device)
    with torch.no_grad():
        for target, source in zip(_member_networks(merged), rldk):
            target.load_state_dict(source.psi.state_dict())
        merged.norm_mean.copy_(first.norm_mean)
        merged.norm_std.copy_(first.norm_std)
    return merged


def _member_networks(net: RLDK) -> list[nn.Module]:
    """The member MLPs of an RLDK's ψ (one unless it stacks several)."""
    return list(net.psi.members) if isinstance(net.psi, MemberStack) else [net.psi]


def _last_layers(net: RLDK) -> list[tuple[nn.Module, nn.Linear]] | None:
    """Each member of ψ as the layers before its last and that last linear layer; None where a
    member is not an `mlp` (a ψ someone replaced)."""
    split: list[tuple[nn.Module, nn.Linear]] = []
    for member in _member_networks(net):
        last = member[-1] if isinstance(member, nn.Sequential) and len(member) else None
        if not isinstance(last, nn.Linear) or not isinstance(member, nn.Sequential):
            return None
        split.append((member[:-1], last))
    return split


def build_model(config: ModelConfig, seed: int | None = 0) -> KoopmanNet:
    """An RLDK or autoencoder model from its config, its weights initialised from `seed`.

    Parameters
    ----------
    config : ModelConfig
        The architecture.
    seed : int, optional
        The weights' seed (None: torch's global generator).

    Returns
    -------
    KoopmanNet

    Raises
    ------
    ValueError
        For an unknown kind.
    """
    kinds = {"rldk": RLDK, "autoencoder": DeepKoopmanAE}
    if config.kind not in kinds:
        raise ValueError(f"kind: expected 'rldk' or 'autoencoder', got {config.kind!r}")
    if seed is None:
        return kinds[config.kind](config)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return kinds[config.kind](config)


def _layers(seq: nn.Module) -> list[tuple]:
    """(weight, bias) per linear layer; a `MemberStack` as one MLP with block-diagonal weights."""
    if isinstance(seq, MemberStack):
        parts = [_layers(m) for m in seq.members.children()]
        return [
            (
                np.vstack([p[j][0] for p in parts]) if j == 0 else block_diag(*[p[j][0] for p in parts]),
                np.concatenate([p[j][1] for p in parts]),
            )
            for j in range(len(parts[0]))
        ]
    return [
        (m.weight.detach().cpu().numpy().copy(), m.bias.detach().cpu().numpy().copy())
        for m in seq.modules()
        if isinstance(m, nn.Linear)
    ]


def to_koopman_model(net: KoopmanNet, dt: float, info: dict | None = None, data: Dataset | None = None):
    """The numpy `KoopmanModel` (what files hold and the Rust core runs) of a torch model.

    Parameters
    ----------
    net : KoopmanNet
        A trained RLDK or autoencoder.
    dt : float
        The data's step.
    info : dict, optional
        Metadata for the model's ``info``.
    data : Dataset, optional
        The training data, whose system and state and input names the model records.

    Returns
    -------
    KoopmanModel
    """
    from ..koopman_model import KoopmanModel, describe_data

    cfg = net.config
    as_np = lambda t: t.detach().cpu().numpy().copy()  # noqa: E731
    fixed = []
    if isinstance(net, DeepKoopmanAE):
        kind, encoder, decoder = "autoencoder", _layers(net.encoder), _layers(net.decoder)
    elif isinstance(net, RLDK):
        kind, encoder, decoder = "rldk", _layers(net.psi), []
        if cfg.fourier_features:
            fixed = [(as_np(net.fourier_weight).astype(np.float64), as_np(net.fourier_bias).astype(np.float64))]
    else:
        raise TypeError(f"net: expected an RLDK or DeepKoopmanAE, got {type(net).__name__}")
    model = KoopmanModel(
        kind=kind,
        n_states=cfg.n_states,
        n_inputs=cfg.n_inputs,
        dt=float(dt),
        K=as_np(net.K),
        B=as_np(net.B),
        x_eq=as_np(net.x_eq),
        norm_mean=as_np(net.norm_mean),
        norm_std=as_np(net.norm_std),
        activation=cfg.activation,
        encoder=encoder,
        decoder=decoder,
        info={"model_config": cfg.to_dict(), **(info or {})},
        members=cfg.members,
        fixed=fixed,
        c=as_np(net.c),
        **(describe_data(data) if data is not None else {}),
    )
    if net.frame is None:
        return model
    # Trained in the training data's standardised frame: back to the user's units, at the frame's anchor.
    user = net.frame.to_user(model)
    user.info["model_config"] = {**cfg.to_dict(), "x_eq": user.x_eq.tolist()}
    return user


def from_koopman_model(model: KoopmanModel) -> KoopmanNet:
    """A torch module with the weights of a numpy `KoopmanModel`.

    Parameters
    ----------
    model : KoopmanModel
        An ``"rldk"`` (with its members) or ``"autoencoder"`` model.

    Returns
    -------
    KoopmanNet

    Raises
    ------
    ValueError
        For a model of another kind.
    """
    if model.kind not in ("rldk", "autoencoder"):
        raise ValueError(f"kind: only 'rldk' and 'autoencoder' models have a torch form, got {model.kind!r}")
    nets = model.member_layers()
    cfg = ModelConfig(
        n_states=model.n_states,
        n_inputs=model.n_inputs,
        kind=model.kind,
        hidden=[w.shape[0] for w, _ in nets[0][:-1]],
        activation=model.activation,
        n_observables=nets[0][-1][0].shape[0],
        x_eq=model.x_eq.tolist(),
        members=model.members,
        fourier_features=sum(w.shape[0] for w, _ in model.fixed),
    )
    if model.fixed and model.fixed_activation != "cos":
        raise ValueError(f"fixed: only Fourier features ('cos') have a torch form, got {model.fixed_activation!r}")
    net = build_model(cfg)
    parts: list[tuple[nn.Module, list]]
    if isinstance(net, DeepKoopmanAE):
        parts = [(net.encoder, nets[0]), (net.decoder, model.decoder)]
    else:
        assert isinstance(net, RLDK)
        parts = list(zip(_member_networks(net), nets))
    with torch.no_grad():
        for seq, layers in parts:
            linear = [m for m in seq.modules() if isinstance(m, nn.Linear)]
            for lin, (w, b) in zip(linear, layers):
                lin.weight.copy_(torch.from_numpy(w))
                lin.bias.copy_(torch.from_numpy(b))
        for name in ("K", "B", "c", "norm_mean", "norm_std"):
            getattr(net, name).copy_(torch.from_numpy(getattr(model, name)))
        if model.fixed:
            assert isinstance(net, RLDK)
            net.fourier_weight.copy_(torch.from_numpy(model.fixed[0][0]))
            net.fourier_bias.copy_(torch.from_numpy(model.fixed[0][1]))
    return net
