"""The foundation every other package stands on (docs/architecture.md "Layers"): the driving style, the reward
and the agent interface. Imports only the standard library and NumPy (never torch at module level, never another
crispdrive package), so the simulator, the ONNX runtime and the learned parts share one definition of each.

- `reward`: `RewardWeights`, the raw quantities an episode logs and the reward formula, written once for NumPy and
  torch;
- `style`: the style names, the one style validator `check_style`, the style space g_style (`StyleSpace`);
- `agent`: the `Agent` interface and the `CameraObservation` a camera-only agent sees.
"""
