"""Progressive Neural Network policy/value model (thesis Sec. 3.1, eq. 3.1, Table 4.2, Appendix A).

A PNN is a list of columns. Column 1 is the base agent; every later column c has, in each layer after the
first (heads included), a lateral adapter that reads the same layer's input of all earlier columns t < c:

    h_c^(l+1) = Phi( W_c h_c^(l) + A_c Phi( sum_{t<c} V_{t:c} alpha_{t:c} h_t^(l) ) )        (eq. 3.1)

Earlier columns are frozen. Their activations do not depend on the trainable column, so a trainer can keep them
from the rollout (`forward_with_laterals`, or `lateral_inputs` alone) and pass them to `forward(..., laterals=...)`
in every PPO epoch.

Columns are indexed from 0 in code; command lines, logs and files number them from 1 ("context 1").

    python pnn.py --num-actions 9 --columns 3      # per-layer summary and Table 4.3 counts
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # waiting OpenMP threads sleep, not spin: shared cores (issue 40)

import torch
import torch.nn as nn
import torch.nn.functional as F

from memento_env import atomic_write

# Table 4.2: (filters, kernel, stride, ZeroPad2d (left, right, top, bottom)); the pads give 84->88 and 21->24
# as in Appendix A.1, so the outputs are 21x21, 11x11 and 1x1.
CONV_LAYERS = ((16, 8, 4, (2, 2, 2, 2)), (32, 4, 2, (1, 2, 1, 2)), (256, 11, 1, (0, 0, 0, 0)))
# MinAtar's standard network (Young & Tian 2019): conv 16 3x3 stride 1, ReLU, fully connected 128, ReLU. The fully
# connected layer is written as an 8x8 conv over the 8x8 map (the same 1024 -> 128 weights), so that it gets the
# same eq. 3.1 adapter as Table 4.2's conv3 (V a 1x1 conv on the earlier columns' 16 channels).
MINATAR_CONV_LAYERS = ((16, 3, 1, (0, 0, 0, 0)), (128, 8, 1, (0, 0, 0, 0)))
CHECKPOINT_FORMAT_VERSION = 1
# the adapter forms this code builds, by the name a checkpoint records in its architecture's 'adapter' field: a fork
# that changes PNNBlock's lateral path adds its own name, so that a checkpoint of one form never loads as another
ADAPTER_FORMS = {"eq3.1": "A_c phi(sum_t V_t:c alpha_t:c h_t): V a 1x1 conv (or linear) per earlier column, A with W's "
                          "kernel, stride and padding, one scalar alpha per (layer, earlier column)"}
ADAPTER_FORM = "eq3.1"  # what PNNBlock below implements; checkpoints written before the field have it too


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable or not what the caller expects (one-line message)."""


def _init_layer(layer: nn.Module, std: float) -> nn.Module:
    # CleanRL initialisation: orthogonal weights with gain `std`, zero bias.
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, 0.0)
    if layer.weight.dim() == 4:  # channels-last conv weights, like the activations (see PNNBlock.layer)
        layer.weight.data = layer.weight.data.contiguous(memory_format=torch.channels_last)
    return layer


class PNNBlock(nn.Module):
    """One layer of one column: its own layer W and, for columns > 1, the adapter V (per earlier column), alpha, A."""

    def __init__(self, make_layer, make_laterals: list, relu: bool, alpha_init: float, std: float,
                 pad: tuple[int, int, int, int] = (0, 0, 0, 0)):
        super().__init__()
        self.pad = tuple(pad)  # ZeroPad2d (left, right, top, bottom) in front of W and A (Appendix A)
        self.relu = relu
        num_earlier = len(make_laterals)  # one V per earlier column, from its width to this column's
        self.W = _init_layer(make_layer(), std)
        self.V = nn.ModuleList(_init_layer(make_V(), 1.0 if not relu else math.sqrt(2)) for make_V in make_laterals)
        # one learnable importance scalar per earlier column (Table 4.1: initialised to 0.01)
        self.alpha = nn.Parameter(torch.full((num_earlier,), float(alpha_init))) if num_earlier else None
        self.A = _init_layer(make_layer(), std) if num_earlier else None

    def phi(self, x: torch.Tensor) -> torch.Tensor:
        # Phi = ReLU in hidden layers; identity in the heads (Appendix A.2: Identity-54/57 around the head adapter);
        # in place: x is always a fresh sum or layer output that no backward needs
        return torch.relu_(x) if self.relu else x

    def layer(self, weight: torch.Tensor, bias: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """W's geometry applied with `weight`: Linear, or ZeroPad2d + Conv2d computed the cheapest exact way."""
        if weight.dim() == 2:
            return F.linear(x, weight, bias)
        left, right, top, bottom = self.pad
        if (x.shape[-2] + top + bottom, x.shape[-1] + left + right) == tuple(weight.shape[-2:]):
            # the kernel covers its whole input (Atari conv3 11x11, MinAtar's fully connected 8x8): a matrix product
            # in (H, W, C) order, so channels-last input and weight flatten as views (issue 33: ~half a MinAtar step)
            x = F.pad(x, self.pad) if any(self.pad) else x
            return F.linear(x.permute(0, 2, 3, 1).flatten(1), weight.permute(0, 2, 3, 1).flatten(1),
                            bias)[:, :, None, None]
        if left == right == top == bottom:  # symmetric: the conv pads itself, no padded copy (~19% of a rollout)
            return F.conv2d(x, weight, bias, self.W.stride, padding=left)
        if x.device.type == "cpu":
            # asymmetric (conv2's (1, 2, 1, 2)): the conv pads max(top, bottom) and max(left, right) and the kernel
            # gets zero rows/columns on the sides padded less: the same windows and sums without a padded copy of
            # the input and its gradient (measured on CPU only, so GPUs keep the padded copy; benchmarks/README.md)
            pad_h, pad_w = max(top, bottom), max(left, right)
            weight = F.pad(weight, (pad_w - left, pad_w - right, pad_h - top, pad_h - bottom))
            return F.conv2d(x, weight, bias, self.W.stride, padding=(pad_h, pad_w))
        return F.conv2d(F.pad(x, self.pad), weight, bias, self.W.stride)

    def lateral(self, h_earlier: torch.Tensor) -> torch.Tensor:
        """sum_t V_{t:c} alpha_{t:c} h_t as one layer over the earlier columns' activations concatenated along
        channels (features in the heads): [alpha_1 W_V1 | alpha_2 W_V2 | ...] [h_1; h_2; ...] + sum_t b_Vt
        (one conv and no sum of per-column outputs: ~10% of a column-3 SGD step)."""
        weights = [self.alpha[t] * V.weight for t, V in enumerate(self.V)]
        weight = weights[0] if len(weights) == 1 else torch.cat(weights, 1)
        bias = self.V[0].bias if len(self.V) == 1 else torch.stack([V.bias for V in self.V]).sum(0)
        layer = F.conv2d if weight.dim() == 4 else F.linear  # 1x1 conv (conv layers) or Linear (heads)
        return layer(h_earlier, weight, bias)

    def forward(self, h_own: torch.Tensor, h_earlier: torch.Tensor | None,
                input_scale: float = 1.0) -> torch.Tensor:
        if self.A is None:
            # W (s x) = (s W) x: the first layer takes the frames' 1/255 scaling into its weight (no pass over x)
            weight = self.W.weight * input_scale if input_scale != 1.0 else self.W.weight
            return self.phi(self.layer(weight, self.W.bias, h_own))
        # eq. 3.1: A_c Phi(sum_t V_{t:c} alpha_{t:c} h_t), A with the same padding, kernel and stride as W
        lateral = self.phi(self.lateral(h_earlier))
        return self.phi(self.layer(self.W.weight, self.W.bias, h_own) + self.layer(self.A.weight, self.A.bias, lateral))


def layer_inputs(arch: dict, layers: list) -> list[int]:
    """The input width (channels, or features) of each hidden layer of a column with `layers`, then of its heads."""
    if arch["kind"] == "conv":
        return [arch["obs_shape"][0], *(filters for filters, _, _, _ in layers)]
    return [arch["obs_shape"][0], *layers]


def default_layers(arch: dict) -> list:
    """A column's layers as the architecture gives them: conv_layers (Table 4.2 / MinAtar's), or mlp_hidden."""
    return [list(x) for x in arch["conv_layers"]] if arch["kind"] == "conv" else list(arch["mlp_hidden"])


class Column(nn.Module):
    """One complete sub-network: hidden blocks, then a policy head and a value head on the same features. `layers`
    is this column's (default: the architecture's), `earlier_layers` the earlier columns' its adapters read."""

    def __init__(self, arch: dict, index: int, layers: list | None = None, earlier_layers: list | None = None):
        super().__init__()
        alpha_init, num_actions = arch["alpha_init"], arch["num_actions"]
        layers = default_layers(arch) if layers is None else layers
        earlier_layers = [default_layers(arch)] * index if earlier_layers is None else earlier_layers
        widths = layer_inputs(arch, layers)
        earlier = [layer_inputs(arch, e) for e in earlier_layers]
        blocks = []
        for layer, spec in enumerate(layers):
            i = widths[layer]
            if arch["kind"] == "conv":
                filters, kernel, stride, pad = spec
                def make_layer(i=i, f=filters, k=kernel, s=stride):
                    return nn.Conv2d(i, f, k, s)
                # V: a 1x1 conv from the earlier column's channels to this one's (Appendix A.2: Conv2d-19, 272 params)
                laterals = [lambda e=e[layer], i=i: nn.Conv2d(e, i, 1) for e in earlier] if layer > 0 else []
            else:
                pad = (0, 0, 0, 0)
                def make_layer(i=i, o=spec):
                    return nn.Linear(i, o)
                laterals = [lambda e=e[layer], i=i: nn.Linear(e, i) for e in earlier] if layer > 0 else []
            blocks.append(PNNBlock(make_layer, laterals, True, alpha_init, math.sqrt(2), tuple(pad)))
        self.blocks = nn.ModuleList(blocks)
        self.kind = arch["kind"]
        features = widths[-1]

        def head(out: int):
            return lambda: nn.Linear(features, out)
        # the heads' V reads each earlier column's features (Appendix A.2: Linear-52, 65,792 params)
        lateral_fc = [lambda e=e[-1]: nn.Linear(e, features) for e in earlier]
        # CleanRL: policy head std 0.01 (near-uniform initial policy), value head std 1.0
        self.policy_head = PNNBlock(head(num_actions), lateral_fc, False, alpha_init, 0.01)
        self.value_head = PNNBlock(head(1), lateral_fc, False, alpha_init, 1.0)

    def features(self, x: torch.Tensor, laterals: list[torch.Tensor] | None,
                 input_scale: float = 1.0) -> list[torch.Tensor]:
        """The input of every layer after the first: [h^(1), ..., h^(L)], the last one flattened for the heads;
        the network's input is `input_scale * x`."""
        hiddens, h = [], x
        for layer, block in enumerate(self.blocks):
            if layer == 0:
                h = block(h, None, input_scale)
            else:
                h = block(h, laterals[layer - 1] if laterals else None)
            if layer == len(self.blocks) - 1:
                h = h.flatten(1)
            hiddens.append(h)
        return hiddens

    def heads(self, h: torch.Tensor, lateral: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.policy_head(h, lateral), self.value_head(h, lateral).squeeze(-1)


class PNN(nn.Module):
    """Actor-critic PNN. `forward(obs, column)` returns (logits, value) of that column."""

    def __init__(self, obs_shape: tuple[int, ...], num_actions: int, num_columns: int = 1, alpha_init: float = 0.01,
                 mlp_hidden: tuple[int, ...] = (64, 64), seed: int | None = None):
        super().__init__()
        obs_shape = tuple(int(d) for d in obs_shape)
        if len(obs_shape) not in (1, 3):
            raise ValueError(f"PNN: obs_shape must be (channels, height, width) or (features,), got {obs_shape}")
        if num_columns < 0:
            raise ValueError(f"PNN: num_columns must be >= 0 (0: columns come from add_column), got {num_columns}")
        minatar = len(obs_shape) == 3 and obs_shape[1:] == (10, 10)  # MinAtar's 10x10 grid, else Table 4.2
        self.arch = {
            "format_version": CHECKPOINT_FORMAT_VERSION,
            "kind": "conv" if len(obs_shape) == 3 else "mlp",
            "obs_shape": list(obs_shape),
            "num_actions": int(num_actions),
            "alpha_init": float(alpha_init),
            "conv_layers": [[f, k, s, list(p)] for f, k, s, p in (MINATAR_CONV_LAYERS if minatar else CONV_LAYERS)],
            "mlp_hidden": [int(w) for w in mlp_hidden],
            # uint8 inputs are scaled by this in the first layer: Atari frames 0..255 -> [0, 1]; MinAtar's 0/1 grid
            "input_scale": 1.0 if minatar else 1.0 / 255.0,
            "adapter": ADAPTER_FORM,  # the lateral path's form (ADAPTER_FORMS): a loader refuses one it does not know
        }
        self.column_alpha_inits: list[float] = []  # the alpha each column's adapters started from (Sec. 3.1 sweep)
        self.column_layers: list[list] = []  # each column's layers (a capacity-matched column is wider)
        # the columns that act, in context order (0-based); the others only feed laterals (random_column_pnn's agent)
        self.acting: list[int] | None = None
        self.columns = nn.ModuleList()
        for _ in range(num_columns):
            self.add_column(seed)

    # ----- structure -------------------------------------------------------------------------------------------
    @property
    def num_columns(self) -> int:
        return len(self.columns)

    @property
    def num_actions(self) -> int:
        return self.arch["num_actions"]

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(self.arch["obs_shape"])

    @property
    def acting_columns(self) -> list[int]:
        """The columns that act (0-based, in context order): all of them unless some only feed laterals."""
        return list(range(self.num_columns)) if self.acting is None else list(self.acting)

    def architecture(self) -> dict:
        arch = {**self.arch, "num_columns": self.num_columns, "column_alpha_inits": list(self.column_alpha_inits)}
        if any(layers != default_layers(self.arch) for layers in self.column_layers):  # only when they differ
            arch["column_layers"] = [list(layers) for layers in self.column_layers]
        if self.acting is not None:
            arch["acting_columns"] = [c + 1 for c in self.acting]
        return arch

    def add_column(self, seed: int | None = None, alpha_init: float | None = None, layers: list | None = None) -> None:
        """Append a freshly initialised column with adapters from all earlier ones, and freeze the earlier ones.
        `alpha_init` starts the new column's adapter scalars (default: the model's alpha_init, Table 4.1); `layers`
        its layers (default: the architecture's, e.g. capacity_matched_layers for a wider fresh column)."""
        for column in self.columns:
            column.requires_grad_(False)
            column.eval()
        index = len(self.columns)
        alpha = float(self.arch["alpha_init"] if alpha_init is None else alpha_init)
        layers = default_layers(self.arch) if layers is None else [list(x) if isinstance(x, (list, tuple)) else int(x)
                                                                    for x in layers]
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed + 1000 * index)  # reproducible from the seed, distinct per column
            column = Column({**self.arch, "alpha_init": alpha}, index, layers, self.column_layers)
        device = next(self.columns[0].parameters()).device if index else torch.device("cpu")
        self.columns.append(column.to(device))
        self.column_alpha_inits.append(alpha)
        self.column_layers.append(layers)

    def reinitialise_columns(self, seed: int) -> None:
        """Replace every column's weights by the initialisation add_column(seed) gives it, as if never trained: the
        frozen columns of the control random_column_pnn (with the base's seed: the base column at step 0)."""
        for index, column in enumerate(self.columns):
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed + 1000 * index)  # add_column's stream for this column
                fresh = Column({**self.arch, "alpha_init": self.column_alpha_inits[index]}, index,
                               self.column_layers[index], self.column_layers[:index])
            with torch.no_grad():
                for mine, new in zip(column.parameters(), fresh.parameters()):
                    mine.copy_(new)

    def train(self, mode: bool = True) -> "PNN":
        super().train(mode)
        for column in self.columns[:-1]:
            column.eval()  # frozen columns always run in eval mode
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def _column_index(self, column: int) -> int:
        if not -self.num_columns <= column < self.num_columns:
            raise IndexError(f"column {column} does not exist: the model has {self.num_columns} column(s)")
        return column % self.num_columns

    # ----- forward ---------------------------------------------------------------------------------------------
    def _preprocess(self, obs: torch.Tensor) -> tuple[torch.Tensor, float]:
        """The input as float, and the scale the first layer applies to it."""
        if obs.dtype == torch.uint8:
            # Table 4.2 input: frames scaled to [0, 1] (by the first layer; MinAtar's 0/1 grid is not scaled);
            # channels-last, in which oneDNN's CPU convs run ~2x faster
            return obs.contiguous(memory_format=torch.channels_last).float(), self.arch["input_scale"]
        return obs.float(), 1.0

    def _laterals(self, hiddens: list[list[torch.Tensor]]) -> list[torch.Tensor] | None:
        # hiddens[t][l] (column t, layer l) -> laterals[l]: per layer, the earlier columns' activations
        # concatenated along channels (dim 1), column 1 first; cat keeps the channels-last layout
        if not hiddens:
            return None
        return [hiddens[0][layer] if len(hiddens) == 1 else torch.cat([h[layer] for h in hiddens], 1)
                for layer in range(len(hiddens[0]))]

    def _lateral_inputs(self, x: torch.Tensor, input_scale: float, c: int) -> list[torch.Tensor] | None:
        hiddens: list[list[torch.Tensor]] = []
        with torch.no_grad():  # frozen columns: no graph
            for t in range(c):
                hiddens.append(self.columns[t].features(x, self._laterals(hiddens), input_scale))
        return self._laterals(hiddens)

    def lateral_inputs(self, obs: torch.Tensor, column: int = -1) -> list[torch.Tensor] | None:
        """Activations of the frozen columns < `column` that its adapters read: laterals[layer] is the input of
        layer `layer + 1` of every earlier column, concatenated along dim 1 (column 1's channels first), batch
        first; None for column 1."""
        c = self._column_index(column)
        return self._lateral_inputs(*self._preprocess(obs), c) if c > 0 else None

    def forward(self, obs: torch.Tensor, column: int = -1,
                laterals: list[torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        logits, value, _ = self.forward_with_laterals(obs, column, laterals)
        return logits, value

    def forward_with_laterals(self, obs: torch.Tensor, column: int = -1, laterals: list[torch.Tensor] | None = None
                              ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor] | None]:
        """forward() and the frozen columns' activations it read (= lateral_inputs(obs, column)), from one pass
        over the input: a rollout keeps them for every PPO epoch."""
        c = self._column_index(column)
        x, input_scale = self._preprocess(obs)
        if laterals is None and c > 0:
            laterals = self._lateral_inputs(x, input_scale, c)
        hiddens = self.columns[c].features(x, laterals, input_scale)
        return (*self.columns[c].heads(hiddens[-1], laterals[-1] if laterals else None), laterals)

    def forward_all_columns(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """Every column's (logits, value) from one pass over the columns, for an agent that picks its acting column
        per step (column_selector.py): logits (K, N, A), values (K, N), and each column's head input (N, F)."""
        x, input_scale = self._preprocess(obs)
        hiddens: list[list[torch.Tensor]] = []
        logits, values = [], []
        acting = self.acting_columns
        for c, column in enumerate(self.columns):
            laterals = self._laterals(hiddens)
            hiddens.append(column.features(x, laterals, input_scale))
            if c in acting:  # a column that only feeds laterals has no context of its own
                lg, v = column.heads(hiddens[-1][-1], laterals[-1] if laterals else None)
                logits.append(lg)
                values.append(v)
        return torch.stack(logits), torch.stack(values), [hiddens[c][-1] for c in acting]

    # ----- checkpoints -----------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path | dict, expect: dict | None = None) -> "PNN":
        """Rebuild a model from a checkpoint path (or its loaded dict); `expect` maps architecture fields to values."""
        where = "checkpoint" if isinstance(checkpoint, dict) else str(checkpoint)
        ckpt = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint)
        arch = ckpt["model"]["architecture"]
        form = arch.get("adapter", ADAPTER_FORM)  # a checkpoint from before the field: the only form there was
        if form not in ADAPTER_FORMS:
            raise CheckpointError(f"{where}: architecture field 'adapter' is {form!r}, expected one of "
                                  f"{', '.join(map(repr, ADAPTER_FORMS))} (the adapter forms this code builds; a "
                                  f"checkpoint of another form loads only with the code that wrote it)")
        for field, value in (expect or {}).items():
            found = arch.get(field)
            if (list(found) if isinstance(found, (list, tuple)) else found) != (
                    list(value) if isinstance(value, (list, tuple)) else value):
                raise CheckpointError(f"{where}: architecture field '{field}' is {found}, expected {value}")
        model = cls(arch["obs_shape"], arch["num_actions"], 0, arch["alpha_init"], tuple(arch["mlp_hidden"]))
        model.arch["conv_layers"] = arch["conv_layers"]  # as trained, whatever this version's default
        model.arch["input_scale"] = float(arch.get("input_scale", 1.0 / 255.0))
        model.arch["adapter"] = form
        alphas = arch.get("column_alpha_inits") or [arch["alpha_init"]] * arch["num_columns"]
        for alpha, layers in zip(alphas, arch.get("column_layers") or [None] * len(alphas)):
            model.add_column(alpha_init=alpha, layers=layers)
        if arch.get("acting_columns"):
            model.acting = [int(c) - 1 for c in arch["acting_columns"]]
        try:
            model.load_state_dict(ckpt["model"]["state_dict"])
        except RuntimeError as e:
            first = str(e).strip().splitlines()[0]
            raise CheckpointError(f"{where}: field 'model.state_dict' does not match its architecture ({first})")
        return model


def save_checkpoint(path: str | Path, model: PNN, **extra) -> None:
    """Write {"model": {"architecture", "state_dict"}, **extra} atomically: a crash never leaves a torn file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"model": {"architecture": model.architecture(),
                         "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}}, **extra}
    atomic_write(path, lambda f: torch.save(payload, f))


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict (tensors and plain Python values only) with one-line errors for bad files."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: "
                              f"{str(e).strip().splitlines()[0] if str(e).strip() else 'no detail'})")
    model = ckpt.get("model") if isinstance(ckpt, dict) else None
    if not isinstance(model, dict) or "architecture" not in model or "state_dict" not in model:
        raise CheckpointError(f"{path}: field 'model' missing or incomplete, expected {{'architecture', 'state_dict'}}")
    arch = model["architecture"]
    if arch.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(f"{path}: field 'model.architecture.format_version' is {arch.get('format_version')}, "
                              f"expected {CHECKPOINT_FORMAT_VERSION}")
    return ckpt


def stack_columns(base: PNN, *tops: PNN) -> PNN:
    """A (1 + len(tops))-column agent from separately trained models: column 1 = `base`'s first column, column j+1
    = the single column of tops[j-1] with its adapters zero (V, alpha and A all 0), so that each computes exactly
    what it computed alone. The whole-game controls "Memento (score)" and "fresh Memento (score)": the base column
    until the first score boundary, then each context's single-column agent, played by Memento-PNN's column selector."""
    stacked = PNN(base.obs_shape, base.num_actions, 0, base.arch["alpha_init"], tuple(base.arch["mlp_hidden"]))
    stacked.arch.update(conv_layers=base.arch["conv_layers"], input_scale=base.arch["input_scale"])
    stacked.add_column(alpha_init=base.column_alpha_inits[0], layers=base.column_layers[0])
    stacked.columns[0].load_state_dict(base.columns[0].state_dict())
    for top in tops:
        if (base.arch["kind"] != top.arch["kind"] or base.obs_shape != top.obs_shape
                or base.num_actions != top.num_actions):
            raise CheckpointError(f"stack: the models differ (obs_shape {base.obs_shape} vs {top.obs_shape}, actions "
                                  f"{base.num_actions} vs {top.num_actions}), expected columns of one game")
        if top.num_columns != 1:  # a later column reads its earlier ones: alone it is another function
            raise CheckpointError(f"stack: column {top.num_columns} of the top model has lateral adapters, expected a "
                                  f"single-column model (the Memento agent)")
        stacked.add_column(alpha_init=0.0, layers=top.column_layers[0])  # a capacity-matched column keeps its width
        _copy_column(top.columns[0], stacked.columns[-1], adapters_from=[])
    return stacked


def _copy_column(source: Column, target: Column, adapters_from: list[int]) -> None:
    """target computes what source computes: W (and source's adapters, read from the target model's earlier columns
    adapters_from[t] for source's earlier column t) copied, every other adapter zero (V, alpha and A)."""
    with torch.no_grad():
        for block, own in zip([*target.blocks, target.policy_head, target.value_head],
                              [*source.blocks, source.policy_head, source.value_head]):
            block.W.load_state_dict(own.W.state_dict())
            if block.A is None:
                continue
            for part in [*block.V, block.A]:
                for param in part.parameters():
                    param.zero_()
            block.alpha.zero_()
            if own.A is not None and block.V:  # the first layer has no adapter in any column
                block.A.load_state_dict(own.A.state_dict())
                for t, into in enumerate(adapters_from):
                    block.V[into].load_state_dict(own.V[t].state_dict())
                    block.alpha[into] = own.alpha[t]


def stack_over_untrained(base: PNN, top: PNN) -> PNN:
    """The whole-game agent of random_column_pnn: column 1 = `base`'s first column (it acts until the switch),
    column 2 = top's untrained column 1 (it only feeds laterals), column 3 = top's trained column 2 reading column 2
    through its own adapters (those from column 1 zero); columns 1 and 3 act, by Memento-PNN's score switch."""
    if top.num_columns != 2:
        raise CheckpointError(f"stack: the random_column_pnn model has {top.num_columns} columns, expected 2 (an "
                              f"untrained column and the new column reading it)")
    stacked = stack_columns(base)
    stacked.add_column(alpha_init=0.0, layers=top.column_layers[0])
    _copy_column(top.columns[0], stacked.columns[1], adapters_from=[])
    stacked.add_column(alpha_init=0.0, layers=top.column_layers[1])
    _copy_column(top.columns[1], stacked.columns[2], adapters_from=[1])
    stacked.acting = [0, 2]
    return stacked


def stack_checkpoints(base_path: str | Path, top_paths: str | Path | list, output: str | Path) -> dict:
    """Write stack_columns(base, *tops) as a checkpoint. Its lineage (mode "stacked", one level per top, the last
    top outermost) names the buffer each top model was trained on as its column's buffer (what --policy score reads
    the boundaries from) and every source's sha256."""
    import hashlib

    def sha256(path) -> str:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()

    top_paths = [top_paths] if isinstance(top_paths, (str, Path)) else list(top_paths)
    base_ckpt = load_checkpoint(base_path)
    lineage, tops = base_ckpt.get("lineage"), []
    for top_path in top_paths:
        top_ckpt = load_checkpoint(top_path)
        if (base_ckpt.get("env") or {}).get("env_id") != (top_ckpt.get("env") or {}).get("env_id"):
            raise CheckpointError(f"{top_path}: field 'env.env_id' is {(top_ckpt.get('env') or {}).get('env_id')}, "
                                  f"expected {(base_ckpt.get('env') or {}).get('env_id')} (the game of {base_path})")
        top_lineage = top_ckpt.get("lineage") or {}
        if not top_lineage.get("memento_buffer_sha256"):
            raise CheckpointError(f"{top_path}: field 'lineage.memento_buffer_sha256' is missing, expected a model "
                                  f"trained on a Memento buffer (its states define its column's context)")
        tops.append(PNN.from_checkpoint(top_ckpt))
        over_untrained = top_lineage.get("mode") == "random_column_pnn"
        if over_untrained and len(top_paths) != 1:
            raise CheckpointError(f"{top_path}: a random_column_pnn model stacks alone on its base, expected one top")
        lineage = {"mode": "stacked", "adapters": "zero" if not over_untrained else "zero, except the top column's "
                   "from its untrained column", "parent_checkpoint": str(base_path),
                   "parent_checkpoint_sha256": sha256(base_path), "top_checkpoint": str(top_path),
                   "top_checkpoint_sha256": sha256(top_path), "memento_buffer": top_lineage.get("memento_buffer"),
                   "memento_buffer_sha256": top_lineage.get("memento_buffer_sha256"),
                   "parent_lineage": lineage, "top_lineage": top_lineage}
    base = PNN.from_checkpoint(base_ckpt)
    model = stack_over_untrained(base, tops[0]) if over_untrained else stack_columns(base, *tops)
    save_checkpoint(output, model, env=base_ckpt["env"], column=model.num_columns, mode="stacked", lineage=lineage)
    return lineage


# ----- parameter counts and summary (Table 4.3, Appendix A) ----------------------------------------------------
@dataclass
class ParameterCounts:
    total: int  # conv/linear weights and biases of all columns (Table 4.3 "Network Capacity")
    trainable: int  # the same, of the trainable column only (Table 4.3 "Trainable Parameters")
    alpha: int  # adapter importance scalars, reported separately


def column_parameter_count(arch: dict, layers: list, earlier_layers: list = ()) -> int:
    """Weights and biases of one column with `layers` reading columns with `earlier_layers`: its W, and for a later
    column its adapters V and A (alphas not counted), as count_parameters counts them, without building it."""
    widths, earlier = layer_inputs(arch, layers), [layer_inputs(arch, e) for e in earlier_layers]
    outputs = [(spec[0], spec[1] ** 2) if arch["kind"] == "conv" else (spec, 1) for spec in layers]
    count = 0
    for layer, (out, kernel_area) in enumerate(outputs):
        w = widths[layer] * out * kernel_area + out
        count += w + ((w + sum(e[layer] * widths[layer] + widths[layer] for e in earlier)) if layer and earlier else 0)
    for out in (arch["num_actions"], 1):  # policy and value heads: W, then A and a V per earlier column
        w = widths[-1] * out + out
        count += w + ((w + sum(e[-1] * widths[-1] + widths[-1] for e in earlier)) if earlier else 0)
    return count


def capacity_matched_layers(arch: dict, column: int) -> list:
    """One fresh column's layers with the last hidden layer widened (MinAtar's fc 128, Table 4.2's conv3 256, an MLP's
    last layer) so that it trains as many weights as column `column` (1-based, >= 2) of a PNN with its adapters:
    the capacity-matched control fresh_memento_wide. The count is affine in that width, so it is solved exactly."""
    if column < 2:
        raise ValueError(f"capacity_matched_layers: column {column}, expected >= 2 (a column with adapters)")
    default = default_layers(arch)
    target = column_parameter_count(arch, default, [default] * (column - 1))

    def widened(width: int) -> list:
        layers = [list(x) if isinstance(x, list) else x for x in default]
        if arch["kind"] == "conv":
            layers[-1][0] = width
        else:
            layers[-1] = width
        return layers
    at_0, at_1 = column_parameter_count(arch, widened(0)), column_parameter_count(arch, widened(1))
    return widened(max(1, round((target - at_0) / (at_1 - at_0))))


def count_parameters(model: PNN) -> ParameterCounts:
    total = trainable = alpha = 0
    for name, p in model.named_parameters():
        if name.endswith(".alpha"):
            alpha += p.numel()
            continue
        total += p.numel()
        trainable += p.numel() if p.requires_grad else 0
    return ParameterCounts(total, trainable, alpha)


def summary(model: PNN) -> str:
    """Per-layer table like Appendix A: column, layer, part (W / V_t / A / alpha), output shape, parameters."""
    x = torch.zeros((1, *model.obs_shape), dtype=torch.uint8 if model.arch["kind"] == "conv" else torch.float32)
    shapes: dict[nn.Module, tuple] = {}  # block -> (input shape, output shape)
    hooks = [m.register_forward_hook(lambda mod, i, o: shapes.__setitem__(mod, (list(i[0].shape[1:]),
                                                                                 list(o.shape[1:]))))
             for m in model.modules() if isinstance(m, PNNBlock)]
    with torch.no_grad():
        for c in range(model.num_columns):
            model(x, c)  # run every column's heads so each layer reports its output shape
    for h in hooks:
        h.remove()
    rows = [f"{'column':>6}  {'layer':<12} {'part':<6} {'output shape':<16} {'params':>10}"]
    for c, column in enumerate(model.columns):
        names = [f"conv{i + 1}" if model.arch["kind"] == "conv" else f"fc{i + 1}" for i in range(len(column.blocks))]
        for name, block in [*zip(names, column.blocks), ("policy_head", column.policy_head),
                            ("value_head", column.value_head)]:
            in_shape, out_shape = shapes[block]
            parts = [("W", block.W, out_shape)] + [(f"V{t + 1}", v, in_shape) for t, v in enumerate(block.V)]
            parts += [("A", block.A, out_shape)] if block.A is not None else []
            for part, layer, shape in parts:
                n = sum(p.numel() for p in layer.parameters())
                rows.append(f"{c + 1:>6}  {name:<12} {part:<6} {str(shape):<16} {n:>10,}")
            if block.alpha is not None:
                rows.append(f"{c + 1:>6}  {name:<12} {'alpha':<6} {'':<16} {block.alpha.numel():>10,}")
    counts = count_parameters(model)
    rows += [f"Total params (weights+biases): {counts.total:,}", f"Trainable params: {counts.trainable:,}",
             f"Non-trainable params: {counts.total - counts.trainable:,}", f"Alpha scalars: {counts.alpha:,}"]
    return "\n".join(rows)


@dataclass
class SummaryArgs:
    """Print a PNN's layers and parameter counts (thesis Appendix A, Table 4.3), or stack checkpoints into the
    "Memento (score)" agent (--stack BASE.pt MEMENTO_C2.pt [MEMENTO_C3.pt ...] --output OUT.pt)."""
    num_actions: int = 9
    """number of actions of the game (9 for Asterix / WizardOfWor as in Table 4.3)"""
    columns: int = 1
    """number of columns"""
    obs_shape: tuple[int, ...] = (4, 84, 84)
    """observation shape: 4 84 84 for the Atari stack, C 10 10 (or MinAtar's own 10 10 C) for MinAtar, d for an MLP
    column"""
    alpha_init: float = 0.01
    """initial value of every adapter scalar alpha (Table 4.1)"""
    stack: tuple[str, ...] = ()
    """BASE.pt TOP.pt [TOP.pt ...]: write a checkpoint with column 1 = BASE's column 1, column j+1 = the j-th TOP's
    single column with zero adapters (the whole-game control "Memento (score)"); needs --output"""
    output: str | None = None
    """where --stack writes its checkpoint (.pt)"""


if __name__ == "__main__":
    import sys

    import tyro

    args = tyro.cli(SummaryArgs, description=SummaryArgs.__doc__)
    for name, value in (("--columns", args.columns), ("--num-actions", args.num_actions)):
        if value < 1:
            sys.exit(f"error: {name} {value}: expected a number >= 1")
    if args.stack:
        if len(args.stack) < 2 or not args.output:
            sys.exit("error: --stack needs two or more checkpoints (BASE.pt TOP.pt [TOP.pt ...]) and --output OUT.pt")
        try:
            stack_checkpoints(args.stack[0], args.stack[1:], args.output)
        except (CheckpointError, OSError) as e:
            sys.exit(f"error: {' '.join(str(e).split())}")
        print(f"stacked {args.stack[0]} (column 1) and " + ", ".join(
            f"{t} (column {j})" for j, t in enumerate(args.stack[1:], start=2)) + f", zero adapters -> {args.output}")
    else:
        given = " ".join(map(str, args.obs_shape))
        shape = tuple(args.obs_shape)
        if len(shape) == 3 and shape[:2] == (10, 10) and shape[1:] != (10, 10):  # MinAtar's (height, width, channels)
            shape = (shape[2], 10, 10)
            print(f"--obs-shape {given}: MinAtar's (height, width, channels) order, read as the network's (channels, "
                  f"height, width) = {shape}")
        fits = (len(shape) == 1 and shape[0] >= 1) or (len(shape) == 3 and shape[0] >= 1 and shape[1:] in ((84, 84),
                                                                                                        (10, 10)))
        if not fits:
            sys.exit(f"error: --obs-shape {given} fits neither network: expected C 84 84 (Table 4.2's Atari stack), "
                     f"C 10 10 or MinAtar's 10 10 C, or d (an MLP column)")
        print(summary(PNN(shape, args.num_actions, args.columns, args.alpha_init)))
