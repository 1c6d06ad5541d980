"""Baselines trained and evaluated on the same simulator, routes and metrics as Crisp-Drive (docs/baselines.md).

`model_free`: model-free PPO from the six cameras with stable-baselines3 (the optional `baselines` extra). This
package imports nothing heavy; import `crispdrive.baselines.model_free` for the baseline itself.
"""

SB3_INSTALL_HINT = ("stable-baselines3 is not installed; install the baselines extra: "
                    ".venv/bin/pip install -e '.[baselines]'")


def require_sb3() -> None:
    """Raise a clear error (a ValueError, so the CLI prints it without a traceback) when SB3 is missing."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise ValueError(SB3_INSTALL_HINT) from None


__all__ = ["SB3_INSTALL_HINT", "require_sb3"]
