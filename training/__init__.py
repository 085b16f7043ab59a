"""Running, checking and training policies; the ``uav-formation`` command line.

``training.make_vec_env`` needs the ``train`` extra (SB3, torch); it is imported on first use.
"""


def __getattr__(name):
    if name in ("make_vec_env", "FormationVecEnv"):
        from . import vec_env

        return getattr(vec_env, name)
    raise AttributeError(f"module 'training' has no attribute {name!r}")
