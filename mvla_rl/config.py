"""Policy configuration: nested dataclasses with the paper's switches, and presets.

Defaults are small models that train from scratch on 2 CPU cores; the reference sizes
of the paper (DINOv2 + SigLIP, a 7B LM, a 24-layer DiT) are reached through the HF
backbone paths and larger widths.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from mvla_rl.schema import check_types

Stem = Literal["patch", "conv"]  # VisionConfig.stem: the from-scratch ViTs' patch embedding


def _at_least(cfg: Any, section: str, low: float, *names: str) -> None:
    """Raise a ``ValueError`` naming ``section.name`` if a field is below ``low``."""
    for name in names:
        value = getattr(cfg, name)
        if value < low:
            raise ValueError(f"{section}.{name}={value} must be >= {low}")


def _square(value: int, what: str) -> None:
    if round(value**0.5) ** 2 != value:
        raise ValueError(f"{what}={value} must be a square number")


@dataclass
class VisionConfig:
    """Two parallel ViTs (DINOv2-style and SigLIP-style) whose patch tokens are
    concatenated along channels. ``*_path``: a local HF checkpoint instead."""

    image_size: int = 64  # input frames are image_size x image_size RGB
    patch_size: int = 8  # ViT patch size (tokens = (image_size / patch)^2)
    dino_width: int = 64  # width of the DINOv2-style ViT
    siglip_width: int = 64  # width of the SigLIP-style ViT
    depth: int = 2  # blocks of each ViT
    heads: int = 4  # attention heads of each ViT
    # patch | conv: a 3x3 convolution max-pooled per patch (encoders.vit.ConvStem), so a
    # token says what is in its patch wherever it sits; matters for colour matching
    stem: Stem = "patch"
    stem_channels: int = 16  # channels of the conv stem
    cameras: tuple[str, ...] = ("image",)  # keys under "observation"; one token set per view
    history: int = 1  # frames per camera: k > 1 reads the last k frames stacked on channels (CatFrames)
    dino_path: str | None = None  # a local DINOv2 HF checkpoint instead
    siglip_path: str | None = None  # a local SigLIP HF checkpoint instead
    # scale and shift each tower's stem features by a projection of the instruction's words
    # (FiLM, as RT-1's instruction-conditioned image tower), zero-initialised: the towers can
    # pick out what the instruction names before pooling mixes it with the rest of the patch
    instruction_film: bool = False
    film_width: int = 32  # the instruction's bag-of-words embedding (encoders.vlc.InstructionWords)

    def __post_init__(self) -> None:
        if isinstance(self.cameras, list):  # from YAML / JSON
            self.cameras = tuple(self.cameras)
        check_types(self, "vision.")
        names = ("image_size", "patch_size", "dino_width", "siglip_width", "depth", "heads")
        _at_least(self, "vision", 1, *names, "stem_channels", "history", "film_width")
        if self.instruction_film and (self.dino_path or self.siglip_path):
            raise ValueError(
                "vision.instruction_film conditions the from-scratch towers' stems: "
                "drop vision.dino_path / vision.siglip_path or set vision.instruction_film=false"
            )
        if not self.cameras:
            raise ValueError("vision.cameras is empty: name at least one image key under 'observation'")


@dataclass
class PerceptionConfig:
    """SE-bottleneck compression of the raw visual tokens to perceptual tokens."""

    hidden: int = 128  # reference 512
    se_reduction: int = 16  # 512 -> 32 in the reference
    width: int = 64  # d_p, reference 256
    # scale and shift the perceptual tokens by a projection of the cognitive token (FiLM, as
    # RT-1 conditions its vision on the instruction), zero-initialised so it starts as the
    # paper's unconditioned tokens: what the instruction names can stand out where it is
    instruction_film: bool = False

    def __post_init__(self) -> None:
        check_types(self, "perception.")
        _at_least(self, "perception", 1, "hidden", "se_reduction", "width")


@dataclass
class CognitionConfig:
    """Causal LM over the projected visual tokens and the tokenised prompt; its hidden
    state at the end-of-sequence token is c (``encoders.cognitive``)."""

    width: int = 128  # d_c
    depth: int = 2  # LM blocks
    heads: int = 4  # LM attention heads
    # bytes: one token per UTF-8 byte; bpe: the byte-level BPE trained on the suite's prompts
    # (a word a token, unknown words in pieces down to bytes; saved with the checkpoint;
    # cheaper, but learned the shell game's memory less: docs/findings.md)
    tokenizer: Literal["bpe", "bytes"] = "bytes"
    vocab_size: int = 512  # the LM's token embeddings (at least the tokeniser's vocabulary)
    max_prompt_tokens: int = 128  # longest prompt, in tokens (the suite's longest: 22 BPE, 103 bytes)
    # prompt_first: [prompt; visual; EOS], the prompt's keys and values computed once per
    # distinct prompt (a departure from the paper, learned as well: docs/findings.md);
    # visual_first: [visual; prompt; EOS], the paper's order, the whole sequence for every
    # frame. The built-in LM's; an HF LM reads visual first
    layout: Literal["prompt_first", "visual_first"] = "prompt_first"
    visual_tokens: int = 16  # visual tokens fed to the LM (patch grid average-pooled to this; 0: the grid)
    # the prompt template around the instruction
    prompt: str = "What action should the robot take to {instruction}?"
    lm_path: str | None = None  # a local HF causal LM instead

    def __post_init__(self) -> None:
        check_types(self, "cognition.")
        _at_least(self, "cognition", 1, "width", "depth", "heads", "vocab_size", "max_prompt_tokens")
        _at_least(self, "cognition", 0, "visual_tokens")
        if self.visual_tokens:
            _square(self.visual_tokens, "cognition.visual_tokens")
        if "{instruction}" not in self.prompt:
            raise ValueError(f"cognition.prompt={self.prompt!r} must contain '{{instruction}}'")


@dataclass
class MemoryConfig:
    """The perceptual-cognitive memory bank and its Table VII ablation switches."""

    enabled: bool = True  # the memory bank (off: the reactive policy)
    length: int = 16  # L
    layers: int = 2  # retrieval layers
    heads: int = 4  # retrieval attention heads
    streams: Literal["both", "perceptual", "cognitive"] = "both"  # which streams have a bank
    fusion: Literal["gate", "add"] = "gate"  # gate (the paper) or a plain sum of retrieved and current tokens
    # when full: merge similar neighbours (the paper) or drop the oldest
    consolidation: Literal["merge", "fifo"] = "merge"
    merged_timestep: Literal["earliest", "mean"] = "earliest"  # a merged entry's timestep
    timestep_encoding: bool = True  # sinusoidal timestep encoding on the keys
    write: Literal["fused", "raw"] = "fused"  # the paper writes the fused tokens
    # training in sequence mode: entries written within a window keep their gradient, so a
    # decision's loss reaches the encoding of the frames it recalls (truncated BPTT over
    # the window; the window's final state is still detached). The paper detaches them.
    backprop_writes: bool = False
    # retrieval keys projected with the queries' weights: attention starts as a lookup by
    # content similarity (a current cube attends to the stored cube of its colour). The
    # paper's projections are separate; a lookup by position (the shell game's) needs none
    shared_qk: bool = False
    # random (the paper) | query: the key projection starts as a copy of the query one and
    # is trained apart, so a current token starts by attending to the stored tokens most like it
    key_init: Literal["random", "query"] = "random"
    qk_norm: bool = False  # cosine attention scores times a learnable per-head temperature (QK-norm)
    # the fusion gate's initial bias: sigmoid(gate_bias) is the retrieved tokens' initial share
    # (0: half, the paper's; > 0 toward the memory, < 0 toward the current frame)
    gate_bias: float = 0.0
    # the perceptual retrieval's queries and keys also carry each token's place in its frame
    # (a learned embedding; the paper's keys carry the timestep alone), so that with
    # key_init=query a current token starts by attending to the stored tokens at its place
    token_position: bool = False

    def __post_init__(self) -> None:
        check_types(self, "memory.")
        _at_least(self, "memory", 1, "length", "layers", "heads")


@dataclass
class RecurrentConfig:
    """The LSTM baseline: a TorchRL ``LSTMModule`` over [mean perceptual token; cognitive
    token] whose output is added to the cognitive token (the memory bank off)."""

    enabled: bool = False  # the LSTM baseline
    hidden: int = 128  # LSTM hidden size
    layers: int = 1  # LSTM layers

    def __post_init__(self) -> None:
        check_types(self, "recurrent.")
        _at_least(self, "recurrent", 1, "hidden", "layers")


@dataclass
class WorldModelConfig:
    """The latent video world model (``mvla_rl.imagination.world_model``): trained alone by
    ``recipes/train_world_model.py`` and read, frozen, by MemoryVLA++'s imagination."""

    horizon: int = 4  # K imagined future frames
    image_size: int | None = None  # frames' side in pixels (None: the policy's or the dataset's)
    latent_channels: int = 4  # the VAE's latent channels
    vae_channels: tuple[int, ...] = (16, 32, 32, 32)  # the VAE's widths: three downsamplings, 64 -> 8
    unet_channels: tuple[int, ...] = (32, 64)  # the UNet's widths, multiples of 32 (its GroupNorm)
    text_width: int = 64  # the instruction embedding's width (the UNet's cross-attention)
    max_prompt_bytes: int = 96  # instruction bytes read
    train_steps: int = 100  # diffusion steps of the training schedule
    # frames before the current one in the conditioning: two give velocity and its change
    # (0: the current frame alone, which shows where a thing is, not where it goes)
    past_frames: int = 2
    change_threshold: float = 0.2  # decoded change (0-1 colour) from which a pixel is the decoded future
    pretrained: str | None = None  # a local SVD directory (unet/, vae/): its weights and sizes

    def __post_init__(self) -> None:
        for key in ("vae_channels", "unet_channels"):  # from YAML / JSON
            if isinstance(getattr(self, key), list):
                setattr(self, key, tuple(getattr(self, key)))
        check_types(self, "world_model.")
        if self.change_threshold <= 0:
            raise ValueError(f"change_threshold must be > 0, got {self.change_threshold}")
        _at_least(self, "world_model", 1, "horizon", "latent_channels", "text_width", "train_steps")
        _at_least(self, "world_model", 0, "past_frames")


# ImaginationConfig's keys before the world model's config was embedded (old checkpoints)
_LEGACY_IMAGINATION = {
    "horizon": "horizon",
    "past_frames": "past_frames",
    "latent_channels": "latent_channels",
    "vae_channels": "vae_channels",
    "unet_channels": "unet_channels",
    "text_width": "text_width",
    "world_model_path": "pretrained",
}


@dataclass
class ImaginationConfig:
    """MemoryVLA++ latent imagination (paper Sec. III-D) and its Table VIII switches."""

    enabled: bool = False  # latent imagination (MemoryVLA++)
    # the world model it reads (its horizon is the K imagined steps; image_size: the policy's)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    denoise_steps: int = 1  # partial denoising: 1, 3 or 5
    tokens: int = 16  # N_z latent tokens per imagined step (FPN output)
    queries: int = 8  # N_q former queries per step
    heads: int = 4  # former / integration attention heads
    refresh: int = 1  # run the world model every n policy calls, reuse the carried latents between
    integration: Literal["mem_guided", "add"] = "mem_guided"  # memory-guided gate (the paper) or a plain sum
    trainable_world_model: bool = False  # the paper freezes it
    noise_seed: int = 0  # fixed noise: a frame's features never change (cacheable)

    def __post_init__(self) -> None:
        if isinstance(self.world_model, dict):
            try:
                self.world_model = WorldModelConfig(**self.world_model)
            except (TypeError, ValueError) as e:  # named by its place in the policy's config
                raise type(e)(f"imagination.{e}") from None
        check_types(self, "imagination.")
        _at_least(self, "imagination", 1, "denoise_steps", "tokens", "queries", "heads", "refresh")
        _square(self.tokens, "imagination.tokens")


@dataclass
class ProprioConfig:
    """The robot's own state (``("observation", key)``, e.g. the suite's ``[x, y, z, roll,
    pitch, yaw, gap, cmd_x, cmd_y, cmd_z]``) as an input, as in LeRobot's and Octo's
    policies: normalised to [-1, 1] from dataset statistics and added, through an MLP, to the cognitive token
    after memory and imagination (the bank keeps image and language only). The paper's
    policies see images alone; off gives that. On by default: the suite's fixed front
    camera at 32-64 px barely separates depth from height, and without the state the
    small from-scratch policies descend before they reach the object."""

    enabled: bool = True  # the robot state as an input
    key: str = "state"  # read at ("observation", key)
    dim: int = 10  # state width (set from the dataset)

    def __post_init__(self) -> None:
        check_types(self, "proprio.")
        _at_least(self, "proprio", 1, "dim")


@dataclass
class ActionConfig:
    """DiT diffusion action expert with classifier-free guidance."""

    action_dim: int = 7  # action width (the suite: 7)
    chunk: int = 16  # actions per predicted chunk
    width: int = 128  # DiT width
    depth: int = 4  # DiT blocks
    heads: int = 4  # DiT attention heads
    train_steps: int = 100  # diffusion steps in training (squaredcos_cap_v2)
    # what the DiT predicts: the clean chunk, or the noise (the paper's "epsilon"). Trained
    # from scratch for a few thousand steps, epsilon prediction does not fit the demos and
    # sample prediction does (tools/diagnose_fit.py), so sample is the default
    prediction: Literal["sample", "epsilon"] = "sample"
    inference_steps: int = 10  # DDIM steps at inference
    cfg_scale: float = 1.5  # classifier-free guidance scale (<= 1: no guidance)
    cfg_dropout: float = 0.1  # fraction of training samples with the null condition
    repeat: int = 4  # each batch repeated with fresh noise and timesteps
    # token: the condition is only the prepended token (the paper); adaln: it also scales
    # and shifts every block's LayerNorms (DiT's adaLN), a stronger path for the condition
    conditioning: Literal["token", "adaln"] = "token"
    # add a fixed 2-D sin-cos encoding of each perceptual token's cell in its view's patch
    # grid to the tokens the expert reads (a departure from the paper): otherwise where a
    # token sits is only in the ViT's small learned position embedding, and the expert
    # learns to read it slowly (docs/findings.md: finding the named cube)
    perceptual_position: bool = False
    # an auxiliary loss (a departure from the paper, 0: none): an MLP on the tokens the DiT
    # reads (the perceptual tokens and the cognitive token, memory and state included)
    # regresses the clean chunk, weighted by this against the diffusion loss. It is a short,
    # noise-free path from the action to the retrieval; the head is used in training only
    aux_weight: float = 0.0
    # what the auxiliary head reads of the perceptual tokens: their mean, or all of them
    # flattened (each token's place kept: where in the frame the retrieved cue was)
    aux_tokens: Literal["mean", "all"] = "mean"
    # a foresight loss (a departure from the paper, 0: none): a second head of the same shape
    # regresses, from each frame before a decision (``decision_frames``: the first move after
    # an opening hold, found from the demo actions alone), the clean chunk at that decision.
    # In a memory task the frames of the cue and of the delay then carry a target that the
    # cue decides, so the cue must be written legibly and carried forward; used in training only
    foresight_weight: float = 0.0
    # the foresight head also reads the decision frame's own perceptual tokens ("mean": their
    # mean, "all": all of them flattened, each token's place kept; as the encoder gives them,
    # before any memory) where that frame is in the window: the decision may depend on what
    # only the decision frame shows (RememberColor: where the cue's colour lies), so the
    # earlier frames' target is answerable from the cue and the decision's scene together,
    # and what they must carry is the cue; training only
    foresight_context: Literal["none", "mean", "all"] = "none"
    # a recall loss (a departure from the paper, 0: none): a third head on the tokens the DiT
    # reads regresses, at every later frame of the window, the episode's first frame's encoder
    # tokens' mean (no gradient into that target, standardised per feature over the batch).
    # The suite's memory tasks show their cue first: the retrieval gets a target
    # at every frame from the start, not only once the answer is learned; training only
    recall_weight: float = 0.0
    # the read-out heads (aux, foresight, recall) standardise what they read per feature (BatchNorm):
    # the tokens vary little across episodes beside their common part (a ball a few pixels
    # wide), and unstandardised a head learns that part slowly from a few windows a step
    readout_norm: bool = False
    # the action read-out heads (aux, foresight) classify each normalised action value into
    # this many bins evenly over [-1, 1] (cross-entropy, RT-1's discretisation; their chunk is
    # the bins' expected value); 0: they regress it (MSE). Where the answer is one of a few
    # places (which cup, which cube), a regression of the place learns slowly what a
    # classification of it learns at once (docs/findings.md); training only
    readout_bins: int = 0
    # a choice loss (a departure from the paper, 0: none): a head on the tokens the DiT reads
    # classifies, at each decision frame only, which of ``choice_classes`` places the decision
    # moves to (``data.sampling.decision_choices``: each task's decision moves clustered, from
    # the actions alone), with cross-entropy averaged over the decision frames. The memory's
    # answer gets a loss of its own, neither spread over a chunk's values nor over frames that
    # need no memory; training only
    choice_weight: float = 0.0
    choice_classes: int = 3  # how many places a decision chooses among (the choice head's classes)
    # the DiT's condition token also carries the choice head's probabilities (detached,
    # embedded by a zero-initialised linear map; a departure from the paper). The head reads
    # the tokens standardised (``readout_norm``), where the DiT reads them raw and learns the
    # cue's small variation slowly; the head then runs at inference too
    choice_condition: bool = False
    # with ``choice_condition``, in training the decision frames' condition carries their true
    # place (one-hot) instead of the head's probabilities (teacher forcing): the DiT learns to
    # follow the condition from the first step, not only once the head is right. Other frames,
    # and every frame at inference, get the head's probabilities
    choice_teacher: bool = False

    def __post_init__(self) -> None:
        check_types(self, "action.")
        if self.readout_bins == 1 or self.readout_bins < 0:
            raise ValueError(f"action.readout_bins={self.readout_bins}: use 0 (regression) or >= 2 bins")
        names = ("action_dim", "chunk", "width", "depth", "heads", "train_steps", "inference_steps", "repeat")
        _at_least(self, "action", 1, *names)
        _at_least(self, "action", 0, "aux_weight", "foresight_weight", "recall_weight", "choice_weight")
        if self.choice_condition and not self.choice_weight:
            raise ValueError("action.choice_condition reads the choice head: set action.choice_weight > 0")
        if self.choice_teacher and not self.choice_condition:
            raise ValueError(
                "action.choice_teacher forces the choice condition: set action.choice_condition=true"
            )
        if self.choice_classes < 2:
            raise ValueError(f"action.choice_classes={self.choice_classes}: a choice needs >= 2 places")
        if self.foresight_context != "none" and not self.foresight_weight:
            raise ValueError(
                f"action.foresight_context={self.foresight_context} is read by the foresight head: "
                "set action.foresight_weight > 0"
            )
        if self.inference_steps > self.train_steps:
            raise ValueError(
                f"action.inference_steps={self.inference_steps} must be <= train_steps={self.train_steps}"
            )
        if not 0 <= self.cfg_dropout < 1:
            raise ValueError(f"action.cfg_dropout={self.cfg_dropout} must be in [0, 1)")


@dataclass
class ExecutionConfig:
    """How chunks become actions: CogACT adaptive ensemble, open loop, or the chunk's first
    ``open_loop_steps`` actions as one macro action the env executes (``chunk``)."""

    mode: Literal["ensemble", "open_loop", "chunk"] = "ensemble"  # ensemble | open_loop | chunk
    # K chunks averaged (CogACT's adaptive ensemble); 1: each step's own chunk, the protocol
    # the benchmark tests (K = 2 lifts the reactive policy and costs MemoryVLA: docs/findings.md)
    ensemble_chunks: int = 1
    ensemble_alpha: float = 0.1  # ensemble weight exp(alpha * cos)
    open_loop_steps: int = 8  # actions per chunk executed (open_loop and chunk)
    binarize_gripper: bool = True  # the gripper dim to -1 / +1 at execution
    # inference's small modules (the DiT's denoising step, the world model's UNet, the
    # imagination head): eager, or graphs compiled per input shape (mvla_rl.compiled),
    # torchscript (a second to trace) or inductor (tens of seconds); training is always eager
    compiled: Literal["eager", "torchscript", "inductor"] = "torchscript"

    def __post_init__(self) -> None:
        check_types(self, "execution.")
        _at_least(self, "execution", 1, "ensemble_chunks", "open_loop_steps")


@dataclass
class PolicyConfig:
    vision: VisionConfig = field(default_factory=VisionConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    cognition: CognitionConfig = field(default_factory=CognitionConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    imagination: ImaginationConfig = field(default_factory=ImaginationConfig)
    recurrent: RecurrentConfig = field(default_factory=RecurrentConfig)
    proprio: ProprioConfig = field(default_factory=ProprioConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)

    def __post_init__(self) -> None:
        if self.execution.mode != "ensemble" and self.execution.open_loop_steps > self.action.chunk:
            raise ValueError(
                f"execution.open_loop_steps={self.execution.open_loop_steps} must be <= "
                f"action.chunk={self.action.chunk} (the actions a chunk holds)"
            )

    @classmethod
    def memoryvla(cls, **overrides: Any) -> PolicyConfig:
        """Memory on (the paper's MemoryVLA)."""
        return cls.from_dict(overrides)

    @classmethod
    def memoryvla_pp(cls, **overrides: Any) -> PolicyConfig:
        """Memory and latent imagination on (the paper's MemoryVLA++)."""
        cfg = cls.from_dict(overrides)
        cfg.imagination.enabled = True
        return cfg

    @classmethod
    def framestack(cls, frames: int, **overrides: Any) -> PolicyConfig:
        """The reactive network fed the last ``frames`` frames (the paper's DP(k) rows):
        the perceptual tokens of every frame, the cognitive token of the newest."""
        cfg = cls.reactive(**overrides)
        cfg.vision.history = frames
        return cfg

    @classmethod
    def lstm(cls, **overrides: Any) -> PolicyConfig:
        """The reactive network with an LSTM carried across steps (behaviour-cloned, BPTT
        within each training window), the recurrent baseline."""
        cfg = cls.reactive(**overrides)
        cfg.recurrent.enabled = True
        return cfg

    @classmethod
    def reactive(cls, **overrides: Any) -> PolicyConfig:
        """The same network without the memory bank (the CogACT-like baseline)."""
        cfg = cls.from_dict(overrides)
        cfg.memory.enabled = False
        cfg.imagination.enabled = False
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Build from a (possibly partial) nested dict; unknown keys are errors."""
        kwargs = {}
        for f in dataclasses.fields(cls):
            sub_cls = f.default_factory  # type: ignore[misc]
            given = dict(data.get(f.name, {}))
            if f.name == "imagination":
                given = _migrate_imagination(given)
            names = {g.name for g in dataclasses.fields(sub_cls)}
            unknown = set(given) - names
            if unknown:
                raise ValueError(f"unknown {f.name} config keys: {sorted(unknown)}")
            if isinstance(given.get("cameras"), list):
                given["cameras"] = tuple(given["cameras"])
            kwargs[f.name] = sub_cls(**given)
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown config sections: {sorted(unknown)}")
        return cls(**kwargs)  # each section checks its own types and ranges (__post_init__)


def _migrate_imagination(section: dict[str, Any]) -> dict[str, Any]:
    """An imagination section of a checkpoint saved with the world model's sizes at its top
    level, with them moved into ``world_model`` (an unchanged config otherwise)."""
    legacy = {k: section.pop(k) for k in list(section) if k in _LEGACY_IMAGINATION}
    if legacy:
        wm = dict(section.get("world_model", {}))
        wm.update({_LEGACY_IMAGINATION[k]: v for k, v in legacy.items()})
        section["world_model"] = wm
    return section
