"""Rendered simulator observations for the end-to-end equivariance tests (shared, cached)."""
import numpy as np

_CACHE: dict = {}


def rendered_scenes(pairs, size: int = 32) -> dict:
    """``{"top", "wrist", "state", "instruction"}`` batched over the ``(task, seed)`` pairs: each
    scene reset with its seed and rendered at ``size`` px (cached per pairs and size; a copy of the
    dict is returned)."""
    key = (tuple(pairs), size)
    if key not in _CACHE:
        import sim
        obs = []
        for task, seed in pairs:
            env = sim.TabletopEnv(task, image_size=size)
            o, _ = env.reset(seed=seed)
            obs.append(o)
            env.close()
        _CACHE[key] = dict(top=np.stack([o["top"] for o in obs]), wrist=np.stack([o["wrist"] for o in obs]),
                           state=np.stack([o["state"] for o in obs]), instruction=[o["instruction"] for o in obs])
    return dict(_CACHE[key])


def assert_absolute_actions_rotate(ab0, ab1, theta: float, atol: float = 1e-4) -> None:
    """Absolute actions ``(T, 6)`` of an episode and of the same episode in the scene rotated by
    ``theta``: (x, y) and (cos, sin) rotate by R(theta) (rho_1), z and grip are unchanged."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(ab1[:, :2], ab0[:, :2] @ R.T, atol=atol)
    np.testing.assert_allclose(ab1[:, 3:5], ab0[:, 3:5] @ R.T, atol=atol)
    np.testing.assert_allclose(ab1[:, [2, 5]], ab0[:, [2, 5]], atol=atol)
