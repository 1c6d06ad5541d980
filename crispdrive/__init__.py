"""crispdrive: an open, runnable implementation of Crisp-Drive (world-model RL for end-to-end driving)."""

__version__ = "0.1.0"

from . import sim  # noqa: E402,F401  (registers the gymnasium environments)
from . import agents  # noqa: E402,F401  (registers the learned agent kinds with crispdrive.eval.agents.make_agent)
