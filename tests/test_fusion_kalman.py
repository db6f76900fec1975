"""The track's Kalman steps (edge.fusion.kalman): a direct observation of a static state is the
precision-weighted mean of the prior and the observation."""

from __future__ import annotations

import numpy as np
import pytest

from edge.fusion import kalman


def _spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + 0.5 * np.eye(n))


@pytest.mark.parametrize("seed", range(5))
def test_update_is_the_information_form_posterior(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, z = rng.normal(size=3), rng.normal(size=3)
    p, r = _spd(rng, 3, 0.04), _spd(rng, 3, rng.uniform(0.01, 1.0))
    x_post, p_post = kalman.update(x, p, z, r)
    info = np.linalg.inv(p) + np.linalg.inv(r)
    expected_p = np.linalg.inv(info)
    np.testing.assert_allclose(p_post, expected_p, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(
        x_post, expected_p @ (np.linalg.solve(p, x) + np.linalg.solve(r, z)), rtol=1e-9)


def test_column_state_takes_a_flat_observation_in_its_shape() -> None:
    x = np.array([[1.0], [2.0], [30.0]])
    x_post, p_post = kalman.update(x, np.eye(3), np.array([3.0, 2.0, 32.0]), np.eye(3))
    assert x_post.shape == (3, 1)
    np.testing.assert_allclose(x_post[:, 0], [2.0, 2.0, 31.0])
    np.testing.assert_allclose(p_post, 0.5 * np.eye(3))


def test_predict_adds_the_process_noise_and_keeps_the_state() -> None:
    x, p, q = np.array([1.0, 2.0, 3.0]), np.eye(3), np.diag([1e-4, 1e-4, 1e-2])
    x_prior, p_prior = kalman.predict(x, p, q)
    np.testing.assert_array_equal(x_prior, x)
    np.testing.assert_array_equal(p_prior, p + q)
