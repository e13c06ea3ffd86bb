"""The configs of the learned policy's training: Action-PNet / Action-GNet, prioritized
replay, the DQN update and a training run (its stop's: :mod:`policy.stop_config`).

Defaults are the paper's values (sections III-A and IV-A); where the paper is silent the value
follows the method it cites (DQN [33], prioritized replay [42]) or VPG (Zeng et al. 2018, the
FCN-over-rotations design the nets follow), and each such line says so. :data:`PRESETS` holds
the nets, replay and update of the paper's setting and of the CPU ones; :data:`TRAIN_PRESETS`
the whole configuration of a ``policy-train`` run, the shipped policy's (``dqn-cpu``, the
command's default) included; :class:`StopFitConfig`'s defaults fit the shipped policy's stop.
A comment says what a field means and why it departs from the paper, and names the entry of
docs/experiments/ that measured it. Serialise with :func:`chid.config.to_dict` /
:func:`chid.config.from_dict`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from chid.config import field_default
from chid.push import NUM_DIRECTIONS
from policy.task.rewards import RewardConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
TRUNKS = ("densenet121", "compact")
NORMS = ("batch", "group")
NORM_GROUPS = 8                            # GroupNorm's groups (norm "group"; Wu & He 2018's 32
                                           # is more than the compact stages' 16 channels)


@dataclass(frozen=True)
class QNetConfig:
    """Action-PNet / Action-GNet: the trunks, the head and the input normalisation."""

    # "densenet121" (the paper): one DenseNet-121 trunk on the color-state-map and one on the
    # depth-state-map, features concatenated (2 x 1024 = 2048 channels).
    # "compact" (not in the paper; CPU presets): one small FCN on color and depth stacked as
    # 4 channels, conv-BN-ReLU stages (the first 5x5, the others 3x3) to compact_channels[-1].
    trunk: str = "densenet121"
    input_size: int = 224                  # maps are resized to this before the net (224: paper)
    rotations: int = NUM_DIRECTIONS        # 16 pushing / 16 grasping directions (section III-A)
    head_channels: int = 64                # two BN-ReLU-Conv1x1 blocks: 2048 -> 64 -> 1
    compact_channels: tuple[int, ...] = (16, 32, 64)    # compact trunk's stage widths
    # The compact stages' strides (1 or 2), one per stage; the k-th stride-1 stage after the
    # first is dilated 2^k (policy.nets.qnet.compact_dilations), so each one doubles the field
    # it adds.
    compact_strides: tuple[int, ...] = (2, 2, 2)
    # The head's and the compact trunk's normalisation: "batch" (BatchNorm, the paper's), or
    # "group" (not in the paper): GroupNorm of NORM_GROUPS groups, which normalises each image
    # alone, so that an update on 2 replayed images and acting on one normalise alike. A
    # DenseNet trunk keeps its own BatchNorm. "batch" in every preset: on one seed, "group"
    # separates no more fresh scenes (docs/experiments/group-norm.md).
    norm: str = "batch"
    # Rotated copies are padded to cover the map's diagonal so no pixel leaves the frame
    # (VPG pads its 224 px heightmap to 320 the same way).
    pad_to_diagonal: bool = True
    # Not in the paper. False: the padding is black at depth 0 and Q is upsampled bilinearly
    # from the trunk's cells as VPG does (align_corners=False), which puts a stride-4 cell 1.5 px
    # off the pixel its receptive field is centred on. True: the padding reads as the table
    # (depth 0, chid.geometry.TABLE_COLOR) and each cell sits on its centre pixel
    # (policy.nets.qnet.cells_to_pixels). A net acts with the setting it was trained with. True
    # separates fewer test scenes and pushes more objects off the table: black padding shows the
    # net where the map ends (docs/experiments/terminal-separation.md).
    table_frame: bool = False
    # Input normalisation, defined here once and stored with the weights:
    # color: c / 255, then (c - color_mean) / color_std per channel (ImageNet statistics,
    # which the pretrained DenseNet expects).
    color_mean: tuple[float, float, float] = IMAGENET_MEAN
    color_std: tuple[float, float, float] = IMAGENET_STD
    # depth: d = clip(h / depth_range_m, 0, 1) for heights h in m above the table, then
    # (d - depth_mean) / depth_std. The DenseNet trunk sees d replicated to 3 channels,
    # standardised with the ImageNet statistics (like PR-Net, prnet.model.prepare); the compact
    # trunk sees one channel standardised with their first entries. 0.25 m is PR-Net's range.
    depth_range_m: float = 0.25
    depth_mean: tuple[float, float, float] = IMAGENET_MEAN
    depth_std: tuple[float, float, float] = IMAGENET_STD

    def __post_init__(self):
        if self.trunk not in TRUNKS:
            raise ValueError(f"unknown trunk {self.trunk!r}; choose from {TRUNKS}")
        if self.input_size < 16 or self.input_size % 8:
            raise ValueError(f"input_size must be a multiple of 8 and >= 16, got {self.input_size}")
        if self.rotations < 1 or self.head_channels < 1 or min(self.compact_channels) < 1:
            raise ValueError("rotations, head_channels and compact_channels must be positive")
        if self.norm not in NORMS:
            raise ValueError(f"unknown norm {self.norm!r}; choose from {NORMS}")
        if self.norm == "group" and (min(self.compact_channels) % NORM_GROUPS
                                     or self.head_channels % NORM_GROUPS):
            raise ValueError(f"norm 'group' needs compact_channels and head_channels divisible "
                             f"by {NORM_GROUPS}")
        if len(self.compact_strides) != len(self.compact_channels) \
                or not set(self.compact_strides) <= {1, 2}:
            raise ValueError(f"compact_strides must be 1 or 2 per stage, got {self.compact_strides}")
        if self.depth_range_m <= 0 or min(self.color_std) <= 0 or min(self.depth_std) <= 0:
            raise ValueError("depth_range_m and the standard deviations must be positive")

    @property
    def depth_channels(self) -> int:
        """Channels of the normalised depth input: 3 for a DenseNet trunk, 1 for the compact."""
        return 3 if self.trunk == "densenet121" else 1

    @property
    def stride(self) -> int:
        """Input pixels per output cell of the trunk."""
        return 32 if self.trunk == "densenet121" else math.prod(self.compact_strides)

    @property
    def padded_size(self) -> int:
        """Side of the rotated inputs: the map's diagonal rounded up to the trunk's stride."""
        stride = self.stride
        side = math.ceil(self.input_size * math.sqrt(2)) if self.pad_to_diagonal else self.input_size
        return stride * math.ceil(side / stride)


@dataclass(frozen=True)
class ReplayConfig:
    """Proportional prioritized experience replay [42] (Schaul et al. 2016).

    The paper uses prioritized replay without giving its constants; alpha, beta and eps are
    [42]'s proportional-variant values.
    """

    # Not in the paper. A transition holds two states: 2 x (3 + 2) bytes per pixel, 490 KiB at
    # 224 px, so 10,000 transitions take 4.7 GiB (half the paper's 20,000 push steps).
    capacity: int = 10_000
    size: int = 224                        # stored maps' side: the nets' input_size
    alpha: float = 0.6                     # P(i) = p_i^alpha / sum_k p_k^alpha
    beta_start: float = 0.4                # importance-sampling exponent, annealed linearly ...
    beta_end: float = 1.0                  # ... to 1 (full correction) ...
    beta_steps: int = 20_000               # ... over the paper's 20,000 push steps
    eps: float = 1e-6                      # p_i = |delta_i| + eps: no transition is never drawn

    def __post_init__(self):
        if self.capacity < 1 or self.size < 1 or self.beta_steps < 1:
            raise ValueError("capacity, size and beta_steps must be positive")
        if self.alpha < 0 or not 0 <= self.beta_start <= self.beta_end <= 1 or self.eps <= 0:
            raise ValueError("need alpha >= 0, 0 <= beta_start <= beta_end <= 1 and eps > 0")


@dataclass(frozen=True)
class DQNConfig:
    """The DQN update [33] and exploration (section IV-A)."""

    # Future discount factor (policy-train --gamma). 0 makes the target the reward alone, which
    # separates no more test scenes than 0.5 (docs/experiments/cpu-presets.md, "Reward values").
    gamma: float = 0.5
    target_update: int = 200               # gradient steps between target-network syncs
    # Not in the paper: DQN [33] clips the TD error to [-1, 1], i.e. a Huber loss with delta 1;
    # VPG uses the same loss.
    huber_delta: float = 1.0
    # The next state's value in the TD target: the target net's max over the mask (DQN [33], the
    # paper), or with double = True, Double DQN's (van Hasselt et al. 2016): the target net's Q
    # at the online net's argmax. Not in the paper, and not in the presets: it lowers the
    # overestimation of the greedy pushes' Q but separates fewer test scenes than the max
    # (docs/experiments/double-dqn.md).
    double: bool = False
    # Not in the paper: > 0 keeps an exponential moving average of each net's online weights
    # (and BatchNorm statistics), updated after every gradient step with this decay
    # (torch.optim.swa_utils.AveragedModel), and policy-train writes it as ema.pt beside last.pt;
    # acting, targets and best.pt use the online net as before. 0: none, as in the presets:
    # the average separates no more test scenes than last.pt (docs/experiments/averaged-weights.md).
    ema_decay: float = 0.0
    optimizer: str = "sgd"                 # "sgd" (the paper) or "adam"
    lr: float = 1e-4                       # fixed learning rate
    momentum: float = 0.95                 # SGD only
    weight_decay: float = 2e-5
    epsilon_start: float = 0.4             # epsilon-greedy [31]: 0.4 annealed to 0.1 ...
    epsilon_end: float = 0.1
    # ... "during training"; the paper gives no shape: linear over the push phase.
    epsilon_steps: int = 20_000
    push_steps: int = 20_000               # Action-PNet training steps
    grasp_steps: int = 8_000               # Action-GNet training steps
    batch_size: int = 8                    # not in the paper (its PR-Net batch is 32); one step
                                           # is 8 states x 16 rotations through the target net
    learning_starts: int = 8               # not in the paper: first update once a batch is stored
    seed: int = 0
    # The learned switch from pushing to grasping (section III-A: "the pushing state-action value
    # decreases to a low level when the objects are already separated"; the paper gives no
    # level): the policy stops pushing when the Q of the push it chooses falls below stop_q
    # (policy-fit-stop fits it to trained nets; this default is for unfitted ones). With
    # gamma 0.5, a separated scene's pushes earn -0.1 (no change) or -0.5 (a change cannot
    # separate further), so its Q tends to -0.2 .. -1; a push that separates earns +0.5: 0 lies
    # between them.
    stop_q: float = 0.0

    def __post_init__(self):
        if not 0 <= self.gamma < 1:
            raise ValueError(f"gamma must lie in [0, 1), got {self.gamma}")
        if min(self.target_update, self.epsilon_steps, self.batch_size) < 1:
            raise ValueError("target_update, epsilon_steps and batch_size must be positive")
        if not 0 <= self.epsilon_end <= self.epsilon_start <= 1:
            raise ValueError("need 0 <= epsilon_end <= epsilon_start <= 1")
        if self.optimizer not in ("sgd", "adam"):
            raise ValueError(f"optimizer must be 'sgd' or 'adam', got {self.optimizer!r}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must lie in [0, 1), got {self.ema_decay}")
        if self.lr <= 0 or self.huber_delta <= 0 or self.push_steps < 0 or self.grasp_steps < 0:
            raise ValueError("need lr > 0, huber_delta > 0 and non-negative step counts")


@dataclass(frozen=True)
class DQNPreset:
    """One named setting of the nets, the replay and the update."""

    qnet: QNetConfig = field(default_factory=QNetConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    dqn: DQNConfig = field(default_factory=DQNConfig)

    def __post_init__(self):
        if self.replay.size != self.qnet.input_size:
            raise ValueError(f"the replay stores {self.replay.size} px maps but the nets take "
                             f"{self.qnet.input_size} px: set both to the same size")


PRESETS: dict[str, DQNPreset] = {
    "paper": DQNPreset(),
    # A 2-core CPU. Every line below departs from the paper:
    # - the compact FCN (16-32-64 channels, a 32-channel head) on 64 px maps (0.0123 m/px),
    #   all 16 rotations in one batch for acting and the TD target; its last stage has stride 1
    #   (dilated), so a Q cell is 4 px = 4.9 cm instead of 9.8 cm at stride 8. Its 16-rotation
    #   forward costs what the 8-16-32 stride-8 net's did (rotations and resampling dominate).
    # - Adam at lr 1e-3 and 2 replayed transitions per step (the executed rotation only through
    #   the online net, VPG-style): the paper's SGD at 1e-4, one transition per step, does not
    #   learn on this budget from a randomly initialised net, and ranks separating pushes worse
    #   when fitted to a stored replay's rewards (docs/experiments/cpu-presets.md, "The first
    #   cpu preset").
    # - 10,000 push and 3,000 grasp steps, the replay's beta annealed over the push phase; the
    #   replay holds 2,000 transitions (90 MiB at 64 px, saved in last.pt for --resume).
    "cpu": DQNPreset(qnet=QNetConfig(trunk="compact", input_size=64, compact_channels=(16, 32, 64),
                                     compact_strides=(2, 2, 1), head_channels=32),
                     replay=ReplayConfig(capacity=2_000, size=64, beta_steps=10_000),
                     dqn=DQNConfig(optimizer="adam", lr=1e-3, batch_size=2, learning_starts=2,
                                   push_steps=10_000, grasp_steps=3_000, epsilon_steps=10_000)),
}
# The cpu preset with a trunk and head twice as wide (32-64-128 channels, a 64-channel head;
# 104,513 parameters against 27,169): a push step costs about twice as much, for no gain beyond
# the spread between seeds (docs/experiments/cpu-presets.md, "A wider trunk").
PRESETS["cpu-wide"] = dataclasses.replace(PRESETS["cpu"], qnet=dataclasses.replace(
    PRESETS["cpu"].qnet, compact_channels=(32, 64, 128), head_channels=64))
# The cpu preset on 112 px maps instead of 64 (0.0070 m/px against 0.0123: a 4 cm object is 6 px,
# a Q cell 4 px = 2.8 cm against 4.9 cm), the rest as it is; the replay stores 112 px maps
# (2,000 transitions, 250 MiB). A push step costs about twice the cpu preset's, and its push
# nets separate more test scenes at every seed (docs/experiments/cpu-presets.md, "A finer
# input: cpu-112"). The shipped policy's nets (TRAIN_PRESETS["dqn-cpu"]).
PRESETS["cpu-112"] = dataclasses.replace(
    PRESETS["cpu"], qnet=dataclasses.replace(PRESETS["cpu"].qnet, input_size=112),
    replay=dataclasses.replace(PRESETS["cpu"].replay, size=112))

# The cpu-112 nets with a trunk that sees the corridor of its push: two more 64-channel stages
# of stride 1, dilated 4 and 8 (policy.nets.qnet.compact_dilations), grow the receptive field
# from 25 px (17.5 cm at 112 px, 8.7 cm ahead of the push's start) to 121 px (85 cm, 42 cm
# ahead: the 15 cm push, the largest object and the space it lands in); a 16-rotation forward
# costs about what cpu-112's does, as rotations and resampling dominate
# (docs/experiments/terminal-separation.md).
PRESETS["cpu-field"] = dataclasses.replace(
    PRESETS["cpu-112"], qnet=dataclasses.replace(
        PRESETS["cpu-112"].qnet, compact_channels=(16, 32, 64, 64, 64),
        compact_strides=(2, 2, 1, 1, 1), table_frame=True))


def get_preset(name: str) -> DQNPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown DQN preset {name!r}; choose from {', '.join(PRESETS)}") from None


REWARD_SOURCES = ("prnet", "ground_truth", "final", "local")
METHODS = ("dqn", "supervised")
EXPLORATION = ("random", "heuristic")


@dataclass(frozen=True)
class TrainConfig:
    """``policy-train``: the two phases, the scenes and the bookkeeping of one run."""

    preset: DQNPreset = field(default_factory=lambda: PRESETS["cpu"])
    preset_name: str = "cpu"               # the key of ``preset`` in PRESETS (cards name it)
    # How Action-PNet learns: "dqn" (the paper's method), or "supervised", the paper's Non-RL
    # pushing baseline (section IV-C, Table I): the same net trained by binary cross-entropy on
    # the executed pixel, its target 1 when the push reward judged the push separating (+0.5),
    # then used greedily; gamma plays no part. Action-GNet learns by DQN either way.
    method: str = "dqn"
    # Push reward (section III-C): PR-Net (the paper), the simulator's label, only a final
    # reward once the scene is separated (the paper's Model 1 of Fig. 9), or the local reward of
    # [16] (the rise of Action-PNet's largest Q near the push point, policy.task.rewards.local_q_reward).
    reward: str = "prnet"
    # Local torchvision ImageNet weights for the DenseNet-121 trunks of both nets (the paper
    # initialises them so); None: random initialisation. Loaded once, never downloaded.
    pretrained: str | None = None
    prnet: str | None = None               # PR-Net checkpoint for reward "prnet"; None: the
                                           # package's shipped weights (prnet.shipped)
    nms: bool = True                       # PolicyNMS on the greedy action (Model 1: off)
    # Where epsilon-greedy's exploring actions come from: "random" (the paper, [31]: a random
    # pixel of the action mask, a random heading), or "heuristic" (not in the paper): the
    # scripted policy.agents.scripted.SeparationHeuristic's action, which reads the simulator's
    # segmentation (privileged, at training time only; the nets still see colour and depth and
    # learn from the push reward alone), a random one where it has none inside the mask.
    explore: str = "random"
    angle_reward: bool = True              # eq. (9)'s -lambda dTheta term (Model 1: off)
    # The push reward for a push that changes nothing and for one that pushes an object out of
    # the workspace (section III-C: -0.1 and -5, policy.task.rewards.RewardConfig's). Both at most 0,
    # so that a positive reward still means a separating push (the supervised method's target).
    # Both at -0.5, the aggregation reward, every push that does not separate earns the same,
    # and the push nets separate more test scenes than at the paper's values
    # (docs/experiments/cpu-presets.md, "Reward values"): the shipped policy's
    # (TRAIN_PRESETS["dqn-cpu"]). The defaults stay the paper's, as the rows of docs/results.md do.
    no_change_reward: float = field_default(RewardConfig, "no_change")
    push_out_reward: float = field_default(RewardConfig, "push_out")
    # Training scenes (section IV-A): n in [3, 6] training objects (3..8, as many as the test's
    # largest, separates fewer test scenes on one seed: docs/experiments/training-scenes-to-8.md);
    # easy scenes (gaps between objects) first, then difficult (tightly packed) ones. The paper
    # gives no switch point: the first easy_share of each phase's steps.
    objects: tuple[int, int] = (3, 6)
    easy_share: float = 0.25
    # A push episode ends after 2n pushes (the protocol's success budget), at an environment's
    # end, or after_separation pushes made in a separated scene: those teach the net that a
    # separated scene's pushes are worth little (the Q stop).
    pushes_per_object: int = 2
    after_separation: int = 1
    # Separation ends the push phase (the protocol scores reaching it): True makes the push
    # that reaches S = 1 (the simulator's check, at training time only) a terminal transition
    # whose reward gains completion_reward, and every push made in a separated scene terminal
    # too (its value is its own reward: the signal of the Q stop). With gamma 0.5 and +0.5 for
    # a separating push, completion_reward > 0.5 makes separating in one push worth more than
    # in two (1.5 against 1.25 at 1.0). False (the paper's DQN as the earlier presets ran it):
    # a transition is terminal only at a push-out or an empty table, so the completing push
    # bootstraps from the separated scene's low value and the optimum postpones separation.
    # Off by default: over three seeds of the shipped preset it separates fewer of the shipping
    # rule's scenes than the shipped run (docs/experiments/terminal-separation.md,
    # docs/experiments/terminal-separation-seeds.md).
    separation_terminal: bool = False
    completion_reward: float = 1.0
    grasps_per_object: int = 2
    # 0: a new seeded scene for every episode; k > 0: the episodes cycle through k scenes (a
    # tiny scene set, for tests and overfitting checks)
    train_scenes: int = 0
    checkpoint_every: int = 250            # steps between last.pt writes (at an episode's end)
    eval_every: int = 500                  # steps between evaluations on held-out scenes (best.pt)
    eval_scenes: int = 5                   # held-out training scenes per evaluation ...
    eval_objects: int = 4                  # ... of this many difficult objects
    seed: int = 0

    def __post_init__(self):
        if self.reward not in REWARD_SOURCES:
            raise ValueError(f"unknown push reward {self.reward!r}; choose from {REWARD_SOURCES}")
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose from {METHODS}")
        if self.explore not in EXPLORATION:
            raise ValueError(f"unknown exploration {self.explore!r}; choose from {EXPLORATION}")
        for name in ("no_change_reward", "push_out_reward"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value <= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a number at most 0, "
                                 f"got {value}")
        if not (math.isfinite(self.completion_reward) and self.completion_reward >= 0):
            raise ValueError(f"--completion-reward must be a number at least 0, "
                             f"got {self.completion_reward}")
        if self.method == "supervised" and self.reward == "local":
            raise ValueError("the supervised method's targets are the push reward's separation "
                             "judgements; the local reward of [16] judges by the net's own Q, "
                             "which a supervised net does not estimate")
        lo, hi = self.objects
        if not 1 <= lo <= hi:
            raise ValueError(f"need 1 <= objects min <= max, got {lo} {hi}")
        if not 0 <= self.easy_share <= 1:
            raise ValueError("easy_share must lie in [0, 1]")
        if min(self.checkpoint_every, self.eval_every, self.eval_scenes, self.eval_objects,
               self.pushes_per_object, self.grasps_per_object) < 1 or self.after_separation < 0 \
                or self.train_scenes < 0:
            raise ValueError("step intervals, scene counts and budgets must be positive")
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")


# policy-train --preset NAME: the whole configuration of a run. Each DQN preset of PRESETS, with
# TrainConfig's defaults for the rest (the paper's reward values, seed 0), and each shipped
# model: the run that made its weights, field for field (tests/policy/test_train.py reads the
# config stored in the weights and compares).
TRAIN_PRESETS: dict[str, TrainConfig] = {
    name: TrainConfig(preset=preset, preset_name=name) for name, preset in PRESETS.items()}
# policy/nets/weights/dqn-cpu.pt (data_cards/dqn-cpu.md): the cpu-112 nets on the reward values
# of -0.5 for a push that changes nothing and for a push-out (TrainConfig.no_change_reward), the
# run of seed 1 (docs/experiments/shipped-policy-choice.md). policy-train's default.
TRAIN_PRESETS["dqn-cpu"] = dataclasses.replace(
    TRAIN_PRESETS["cpu-112"], no_change_reward=-0.5, push_out_reward=-0.5, seed=1)
# The cpu-field nets with separation terminal and dqn-cpu's rewards and seed: it separates fewer
# test scenes than dqn-cpu, as the table frame alone does (docs/experiments/terminal-separation.md).
TRAIN_PRESETS["dqn-cpu-field"] = dataclasses.replace(
    TRAIN_PRESETS["cpu-field"], no_change_reward=-0.5, push_out_reward=-0.5,
    separation_terminal=True, seed=1)
DEFAULT_TRAIN_PRESET = "dqn-cpu"


def train_preset(name: str) -> TrainConfig:
    """The :class:`TrainConfig` of ``policy-train --preset NAME`` (:data:`TRAIN_PRESETS`);
    ValueError for an unknown name."""
    try:
        return TRAIN_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose from "
                         f"{', '.join(TRAIN_PRESETS)}") from None
