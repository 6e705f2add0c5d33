"""The TensorDict keys mvla_rl reads and writes beyond TorchRL's (``observation``,
``action``, ``next``, ``is_init``) and the ``torchrl.data.vla`` schema's, in one place,
so that no module imports another for a key."""

from __future__ import annotations

MEMORY_KEY = "memory"  # the memory bank, recurrent state: read at the root, written to ("next", "memory")
FEATURES = "vla_features"  # the policy's intermediate tokens (outputs, for probes and figures)
CHUNK_KEY = ("vla_action", "chunk")  # the action chunk a call planned [*B, T, A]
# training targets of the foresight loss: the chunk at the frame's next decision [B, T, chunk, A]
# and its padding [B, T, chunk] (all True for frames with no decision ahead)
FORESIGHT_KEY = ("vla_action", "foresight")
FORESIGHT_PAD_KEY = ("vla_action", "foresight_is_pad")
# where in its window each frame's next decision frame is [B, T] (-1: not in the window),
# for the foresight head's context (``action.foresight_context``)
FORESIGHT_AT_KEY = ("vla_action", "foresight_at")
# which of ``action.choice_classes`` places each decision frame moves to [B, T] (-1: not a
# decision frame; ``data.sampling.decision_choices``), the choice head's target
CHOICE_KEY = ("vla_action", "choice")
ATTENTION_KEY = (FEATURES, "memory_attention")  # {stream: [*B, L], stream_time, stream_valid}
IMAGINATION_FEATURES_KEY = "imagination_features"  # cached world-model features of a dataset frame
IMAGINATION_FRAMES_KEY = "imagination_frames"  # a frame's last P+1 frames, what the world model reads
DPPO_CHAIN_KEY = "dppo"  # a rollout's denoising chain, for DPPO's likelihoods
DPPO_TOKENS_KEY = "dppo_tokens"  # the conditioning tokens the chain was denoised with
NEXT_KEYS = ("reward", "done", "terminated", "truncated", "success", "score")  # a demo frame's outcome
