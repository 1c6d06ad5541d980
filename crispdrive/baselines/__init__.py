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


def sb3_agent_from_path(path: str):
    """The agent of the spec `sb3:PATH` (registered by crispdrive/agents.py): the baseline of a train-model-free run
    directory or one of its .zip files."""
    if not path:
        raise ValueError(f"agent {'sb3:' + path!r}: give a path after 'sb3:' (a train-model-free run directory or a .zip)")
    require_sb3()
    from .model_free import SB3Agent

    return SB3Agent(path)


__all__ = ["SB3_INSTALL_HINT", "require_sb3", "sb3_agent_from_path"]
