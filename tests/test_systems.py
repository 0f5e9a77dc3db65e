"""System classes: parameters, validation, by-name construction and pickling."""

import pickle

import pytest

import koopfast
from koopfast import CartPole, Duffing, InvalidInputError, Pendulum, VanDerPol, make_system


def test_paper_pendulum_defaults():
    p = Pendulum()
    assert p.parameters() == {"g": 9.81, "length": 5.0, "damping": 0.0}
    assert (p.n_states, p.n_inputs, p.name) == (2, 1, "pendulum")
    assert repr(p) == "Pendulum(g=9.81, length=5.0, damping=0.0)"


@pytest.mark.parametrize("cls,dims", [(Pendulum, (2, 1)), (VanDerPol, (2, 1)), (Duffing, (2, 1)), (CartPole, (4, 1))])
def test_every_system_round_trips(cls, dims):
    s = cls()
    assert (s.n_states, s.n_inputs) == dims
    assert make_system(s.name, s.parameters()) == s
    assert pickle.loads(pickle.dumps(s)) == s


@pytest.mark.parametrize(
    "make,message",
    [
        (lambda: Pendulum(length=0.0), "length: must be finite and > 0"),
        (lambda: Pendulum(g=float("inf")), "g: must be finite"),
        (lambda: CartPole(pole_mass=-1.0), "pole_mass: must be finite and > 0"),
        (lambda: VanDerPol(mu=float("nan")), "mu: must be finite"),
        (lambda: make_system("pendulum", {"mass": 1.0}), "pendulum: unknown parameter\\(s\\) \\['mass'\\]"),
        (lambda: make_system("rocket"), "system: unknown system 'rocket'"),
    ],
)
def test_bad_parameters(make, message):
    with pytest.raises(InvalidInputError, match=message):
        make()


def test_unknown_keyword_names_the_argument():
    with pytest.raises(TypeError, match="mass"):
        Pendulum(mass=1.0)


def test_import_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, koopfast; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
    assert koopfast.__version__
