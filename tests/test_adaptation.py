"""The adaptation law itself (paper Eqs. 8-26), independent of any physics."""

import jax.numpy as jnp
import numpy as np
import pytest

from bioimp import adaptation
from bioimp.errors import BioimpError

from .conftest import xla_compiles


def _gains(**overrides):
    base = dict(
        pi=1.2, delta=0.008, alpha=5.0, beta=0.3, a=0.05, b=10.0, k_min=2.0, k_max=200.0
    )
    return adaptation.make(3, **{**base, **overrides})


def _run(gains, e, e_dot, steps, law="biomimetic", state=None):
    state = adaptation.initial_state(gains) if state is None else state
    for _ in range(steps):
        state, tau_c, v = adaptation.update(gains, state, e, e_dot, law=law, xp=np)
    return state, tau_c, v


def test_zero_error_decays_stiffness_by_a_per_step():
    """eps = 0: gamma = a (Eq. 25), so K falls by a each step to K_min, and u decays (Eq. 26)."""
    g = _gains(k_init=10.0, u_init=4.0)
    g = adaptation.Gains(**{k: np.asarray(v) for k, v in vars(g).items()})
    zero = np.zeros(3)
    state, _, _ = _run(g, zero, zero, 1)
    np.testing.assert_allclose(state.k, 10.0 - 0.05, rtol=1e-6)
    np.testing.assert_allclose(state.u, 0.0, atol=1e-6)  # u - u / exp(0) = 0 at once
    state, tau_c, v = _run(g, zero, zero, 200)
    np.testing.assert_allclose(state.k, 2.0)  # clipped at K_min
    np.testing.assert_allclose(tau_c, 0.0)


def test_original_law_relaxes_by_mu():
    g = _gains(k_init=10.0, u_init=4.0, gamma=0.1, mu=0.9)
    zero = np.zeros(3)
    state, _, _ = _run(g, zero, zero, 1, law="original")
    np.testing.assert_allclose(
        np.asarray(state.k), 9.9, rtol=1e-6
    )  # constant gamma, Eq. 22
    np.testing.assert_allclose(np.asarray(state.u), 4.0 * 0.9, rtol=1e-6)  # Eq. 23


def test_one_step_by_hand():
    g = _gains()
    e, e_dot = np.array([0.1, -0.2, 0.0]), np.array([1.0, 0.5, -2.0])
    state, tau_c, v = adaptation.update(
        g, adaptation.initial_state(g), e, e_dot, xp=jnp
    )
    eps = 1.2 * (e + 0.008 * e_dot)  # Eq. 18
    gamma = 0.05 / (1 + 10 * np.abs(eps))  # Eq. 25
    k = np.clip(2.0 + 0.3 * np.abs(eps) - gamma, 2.0, 200.0)  # Eq. 22
    u = 0.0 + 5.0 * eps - 0.0  # Eq. 26 from u = 0
    np.testing.assert_allclose(np.asarray(state.k), k, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.u), u, rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(v), k * e + 2 * np.sqrt(k) * e_dot, rtol=1e-5
    )  # Eqs. 9, 14
    np.testing.assert_allclose(np.asarray(tau_c), u + np.asarray(v), rtol=1e-5)  # Eq. 8


def test_stiffness_clipped_at_k_max():
    g = _gains(beta=50.0)
    big = np.full(3, 1.0)
    state, _, _ = _run(g, big, np.zeros(3), 100, state=None)
    np.testing.assert_allclose(np.asarray(state.k), 200.0)


def test_numpy_and_jax_agree():
    g = _gains()
    rng = np.random.default_rng(1)
    e, e_dot = rng.normal(size=(2, 5, 3)) * 0.1
    gn = adaptation.Gains(**{k: np.asarray(v, np.float64) for k, v in vars(g).items()})
    sn, tn, _ = adaptation.update(gn, adaptation.initial_state(gn), e, e_dot, xp=np)
    sj, tj, _ = adaptation.update(
        g, adaptation.initial_state(g), jnp.asarray(e), jnp.asarray(e_dot)
    )
    np.testing.assert_allclose(np.asarray(tj), tn, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sj.k), sn.k, rtol=1e-6)


def test_paper_gain_sets():
    for name in adaptation.PAPER_GAINS:
        g = adaptation.paper(name)
        assert g.n_joints == 7 and g.batch_shape == ()
    np.testing.assert_allclose(np.asarray(adaptation.paper("pouring").alpha)[-1], 8.0)
    np.testing.assert_allclose(np.asarray(adaptation.paper("sawing").k_min), 5.0)


def test_batched_make_broadcasts():
    g = _gains(beta=np.linspace(0.1, 1.0, 4)[:, None], pi=np.full(4, 1.3))
    assert g.batch_shape == (4,)
    assert g.beta.shape == (4, 3) and g.alpha.shape == (4, 3) and g.a.shape == (4,)


@pytest.mark.parametrize(
    "override, message",
    [
        ({"beta": [0.3] * 2}, "gains.beta: expected a scalar or 3 values"),
        ({"k_min": -1.0}, "gains.k_min: must be >= 0"),
        ({"k_min": 300.0}, "gains.k_min: must be <= gains.k_max"),
        ({"mu": 1.0}, r"gains.mu: must lie in \(0, 1\)"),
        ({"pi": 0.0}, "gains.pi: must be > 0"),
        ({"alpha": np.nan}, "gains.alpha: must be finite"),
        ({"k_init": 500.0}, "gains.k_init"),
        ({"pi": np.ones(3), "beta": np.ones((4, 3))}, "batch shapes do not broadcast"),
    ],
)
def test_bad_gains(override, message):
    with pytest.raises(BioimpError, match=message):
        _gains(**override)


def test_unknown_law_and_set():
    g = _gains()
    with pytest.raises(BioimpError, match="law"):
        adaptation.update(
            g, adaptation.initial_state(g), jnp.zeros(3), jnp.zeros(3), law="pid"
        )
    with pytest.raises(BioimpError, match="unknown paper gain set"):
        adaptation.paper("welding")


def test_make_puts_the_gains_on_the_device_without_an_xla_program():
    """The gains are cast on the host and copied: casting on the device would compile a small
    XLA program per shape in every process (on a GPU, a compile each). The batch of 53 is a
    shape no other test builds, so a device cast would compile here."""
    base = dict(
        delta=0.008, alpha=5.0, beta=0.3, a=0.05, b=10.0, k_min=2.0, k_max=200.0
    )
    pi = np.linspace(0.8, 1.6, 53)
    with xla_compiles() as compiles:
        gains = adaptation.make(7, **base, pi=pi, batch_shape=(53,))
    assert compiles == []
    assert gains.pi.dtype == jnp.result_type(float) and not gains.pi.weak_type
    assert gains.alpha.shape == (53, 7)
    np.testing.assert_array_equal(gains.pi, jnp.asarray(pi, jnp.result_type(float)))
