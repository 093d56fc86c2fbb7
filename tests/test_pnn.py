"""pnn.py: Table 4.3 parameter counts, freezing, lateral connections and checkpoint round trips."""

import copy
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pnn import PNN, CheckpointError, PNNBlock, count_parameters, load_checkpoint, save_checkpoint

ATARI = (4, 84, 84)
ROOT = Path(__file__).resolve().parents[1]


def atari_batch(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, *ATARI), dtype=torch.uint8, generator=g)


def vector_batch(n=16, seed=0):
    return torch.randn(n, 4, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("columns,total,trainable", [(1, 1_006_394, 1_006_394), (2, 3_147_982, 2_141_588),
                                                     (3, 5_422_482, 2_274_500)])
def test_parameter_counts_equal_table_4_3(columns, total, trainable):
    counts = count_parameters(PNN(ATARI, 9, columns))
    assert (counts.total, counts.trainable) == (total, trainable)
    # one alpha per (layer after the first, earlier column): 4 layers (conv2, conv3, two heads)
    assert counts.alpha == 4 * sum(range(columns))


def test_other_action_counts_change_only_the_heads():
    base, other = PNN(ATARI, 9, 3), PNN(ATARI, 4, 3)
    shapes = lambda m: {k: tuple(v.shape) for k, v in m.state_dict().items()}  # noqa: E731
    a, b = shapes(base), shapes(other)
    assert a.keys() == b.keys()
    differing = {k for k in a if a[k] != b[k]}
    assert differing and all("policy_head" in k for k in differing)
    # each column has W and (for columns > 1) A in the policy head: 9 -> 4 outputs, weights 256 + bias 1
    delta = count_parameters(base).total - count_parameters(other).total
    assert delta == (1 + 2 + 2) * 5 * 257


def test_summary_command_prints_table_4_3_counts():
    out = subprocess.run([sys.executable, "pnn.py", "--num-actions", "9", "--columns", "3"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    assert "Total params (weights+biases): 5,422,482" in out
    assert "Trainable params: 2,274,500" in out
    assert "[16, 21, 21]" in out and "[256, 1, 1]" in out


def test_summary_command_reads_minatars_own_shape_order_and_refuses_a_shape_that_fits_no_network():
    def summary(*shape):
        return subprocess.run([sys.executable, "pnn.py", "--columns", "2", "--obs-shape", *shape], cwd=ROOT,
                              capture_output=True, text=True)
    channels_last, channels_first = summary("10", "10", "4"), summary("4", "10", "10")
    assert channels_last.returncode == 0 and channels_first.returncode == 0
    note, *table = channels_last.stdout.splitlines()
    assert "(4, 10, 10)" in note and table == channels_first.stdout.splitlines()  # MinAtar's column, both orders
    assert "[128, 1, 1]" in channels_first.stdout
    wrong = summary("4", "50", "50")
    assert wrong.returncode != 0 and wrong.stdout == ""
    assert wrong.stderr.strip().count("\n") == 0 and "--obs-shape 4 50 50 fits neither network" in wrong.stderr


@pytest.mark.parametrize("obs_shape,batch", [(ATARI, atari_batch), ((4,), vector_batch)])
def test_training_column_2_leaves_column_1_bit_identical(obs_shape, batch):
    torch.manual_seed(0)
    model = PNN(obs_shape, 3, 1)
    model.add_column()
    obs = batch()
    before = {k: v.clone() for k, v in model.columns[0].state_dict().items()}
    with torch.no_grad():
        col1_logits, col1_value = model(obs, 0)
        col2_logits, col2_value = model(obs, 1)
    assert {id(p) for p in model.trainable_parameters()} == {id(p) for p in model.columns[1].parameters()}
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=1e-3)
    for _ in range(5):
        logits, value = model(obs, 1)
        loss = -torch.log_softmax(logits, -1)[:, 0].mean() + (value - 1.0).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    for k, v in model.columns[0].state_dict().items():
        assert torch.equal(v, before[k]), k
    with torch.no_grad():
        new_logits, new_value = model(obs, 0)
        assert torch.equal(new_logits, col1_logits) and torch.equal(new_value, col1_value)
        after_logits, after_value = model(obs, 1)
    assert not torch.allclose(after_logits, col2_logits) and not torch.allclose(after_value, col2_value)
    model.train()
    assert not model.columns[0].training and model.columns[1].training


def test_backward_through_column_2_leaves_no_grad_on_column_1():
    model = PNN(ATARI, 6, 2)
    logits, value = model(atari_batch(), 1)
    (logits.sum() + value.sum()).backward()
    assert all(p.grad is None for p in model.columns[0].parameters())
    assert all(p.grad is not None for p in model.columns[1].parameters())


def test_lateral_connections_are_live_and_vanish_with_alpha_zero():
    torch.manual_seed(1)
    model = PNN(ATARI, 6, 2)
    obs = atari_batch()
    perturbed = copy.deepcopy(model)
    with torch.no_grad():
        for p in perturbed.columns[0].parameters():
            p.add_(0.05 * torch.randn_like(p))
        ref, _ = model(obs, 1)
        out, _ = perturbed(obs, 1)
        assert not torch.allclose(ref, out)
        for m in (model, perturbed):
            for name, p in m.columns[1].named_parameters():
                if name.endswith("alpha"):
                    p.zero_()
        assert torch.equal(model(obs, 1)[0], perturbed(obs, 1)[0])


def test_cached_laterals_give_the_same_outputs_and_gradients():
    torch.manual_seed(2)
    model = PNN(ATARI, 6, 3)
    obs = atari_batch()
    laterals = model.lateral_inputs(obs)
    # per layer, both frozen columns' activations side by side along channels; conv ones stay channels-last
    assert [tuple(h.shape) for h in laterals] == [(6, 32, 21, 21), (6, 64, 11, 11), (6, 512)]
    assert all(h.is_contiguous(memory_format=torch.channels_last) for h in laterals[:2])
    for layer, h in enumerate(laterals):
        own = [model.columns[t].features(obs.contiguous(memory_format=torch.channels_last).float(), None if t == 0
               else model.lateral_inputs(obs, 1), 1 / 255)[layer] for t in range(2)]
        assert torch.equal(h, torch.cat(own, 1))
    *with_laterals, returned = model.forward_with_laterals(obs)  # the rollout's call: outputs and activations
    assert len(returned) == 3 and all(torch.equal(r, h) for r, h in zip(returned, laterals))
    direct = model(obs)
    assert torch.equal(with_laterals[0], direct[0]) and torch.equal(with_laterals[1], direct[1])
    cached = model(obs, laterals=laterals)
    assert torch.equal(direct[0], cached[0]) and torch.equal(direct[1], cached[1])
    (cached[0].sum() + cached[1].sum()).backward()
    assert all(p.grad is not None for p in model.columns[2].parameters())


@pytest.mark.parametrize("obs_shape,batch", [(ATARI, atari_batch), ((4,), vector_batch)])
def test_checkpoint_round_trip_then_add_column(tmp_path, obs_shape, batch):
    torch.manual_seed(3)
    obs = batch()
    model = PNN(obs_shape, 5, 1)
    save_checkpoint(tmp_path / "c1.pt", model, column=1)
    loaded = PNN.from_checkpoint(tmp_path / "c1.pt", expect={"num_actions": 5, "obs_shape": obs_shape})
    with torch.no_grad():
        assert torch.equal(model(obs)[0], loaded(obs)[0])
    loaded.add_column(seed=7)
    save_checkpoint(tmp_path / "c2.pt", loaded)
    reloaded = PNN.from_checkpoint(tmp_path / "c2.pt")
    assert reloaded.num_columns == 2 and count_parameters(reloaded) == count_parameters(loaded)
    with torch.no_grad():
        for c in (0, 1):
            assert torch.equal(loaded(obs, c)[0], reloaded(obs, c)[0])
            assert torch.equal(loaded(obs, c)[1], reloaded(obs, c)[1])
    assert [p.requires_grad for p in reloaded.columns[0].parameters()] == [False] * len(
        list(reloaded.columns[0].parameters()))
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temp files


def test_new_column_initialisation_is_reproducible_from_the_seed():
    a, b, c = (PNN((4,), 2, 1, seed=0) for _ in range(3))
    a.add_column(seed=11)
    b.add_column(seed=11)
    c.add_column(seed=12)
    sa, sb, sc = (m.columns[1].state_dict() for m in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_bad_checkpoints_give_one_line_errors(tmp_path):
    save_checkpoint(tmp_path / "m.pt", PNN((4,), 2, 1))
    with pytest.raises(CheckpointError, match=r"m\.pt: architecture field 'num_actions' is 2, expected 6"):
        PNN.from_checkpoint(tmp_path / "m.pt", expect={"num_actions": 6})
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"garbage\.pt: not a readable checkpoint") as e:
        load_checkpoint(tmp_path / "garbage.pt")
    assert "\n" not in str(e.value)
    data = (tmp_path / "m.pt").read_bytes()
    (tmp_path / "torn.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"torn\.pt"):
        load_checkpoint(tmp_path / "torn.pt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match=r"foreign\.pt: field 'model'"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(IndexError, match="column 3 does not exist"):
        PNN((4,), 2, 2)(vector_batch(), 3)


def test_a_checkpoint_names_its_adapter_form_and_one_of_another_form_is_refused(tmp_path):
    model = PNN((4,), 2, 2, seed=0)
    save_checkpoint(tmp_path / "m.pt", model)
    ckpt = load_checkpoint(tmp_path / "m.pt")
    assert ckpt["model"]["architecture"]["adapter"] == "eq3.1"
    # a fork's variant with the same parameter shapes (say a gated lateral) must not load as eq. 3.1
    ckpt["model"]["architecture"]["adapter"] = "gated"
    torch.save(ckpt, tmp_path / "gated.pt")
    with pytest.raises(CheckpointError, match=r"gated\.pt: architecture field 'adapter' is 'gated', expected one of "
                                              r"'eq3\.1'") as e:
        PNN.from_checkpoint(tmp_path / "gated.pt")
    assert "\n" not in str(e.value)
    # a checkpoint written before the field existed is the one form there was, and loads as before
    del ckpt["model"]["architecture"]["adapter"]
    torch.save(ckpt, tmp_path / "old.pt")
    old = PNN.from_checkpoint(tmp_path / "old.pt")
    x = vector_batch()
    assert torch.equal(old(x, 1)[0], model(x, 1)[0]) and old.architecture()["adapter"] == "eq3.1"


def reference_forward(model, obs, column):
    """eq. 3.1 written plainly (ZeroPad2d, then W and A as separate layers, V per earlier column)."""
    x = obs.float() / 255.0 if obs.dtype == torch.uint8 else obs.float()
    hiddens = []  # hiddens[t] = inputs of the layers after the first, for column t
    for t in range(column + 1):
        col, h, own = model.columns[t], x, []
        blocks = list(col.blocks)
        for layer, block in enumerate(blocks):
            pad = lambda v: torch.nn.functional.pad(v, block.pad) if v.dim() == 4 else v  # noqa: E731
            out = block.W(pad(h))
            if block.A is not None:
                lateral = sum(V(block.alpha[s] * hiddens[s][layer - 1]) for s, V in enumerate(block.V))
                out = out + block.A(pad(torch.relu(lateral)))
            h = torch.relu(out)
            if layer == len(blocks) - 1:
                h = h.flatten(1)
            own.append(h)
        hiddens.append(own)
    col = model.columns[column]
    heads = []
    for head in (col.policy_head, col.value_head):
        out = head.W(hiddens[column][-1])
        if head.A is not None:
            out = out + head.A(sum(V(head.alpha[s] * hiddens[s][-1]) for s, V in enumerate(head.V)))
        heads.append(out)
    return heads[0], heads[1].squeeze(-1)


@pytest.mark.parametrize("obs_shape,batch", [(ATARI, atari_batch), ((4,), vector_batch)])
def test_fast_forward_equals_the_plain_eq_3_1(obs_shape, batch):
    torch.manual_seed(4)
    model = PNN(obs_shape, 6, 3, alpha_init=0.5)
    obs = batch()
    with torch.no_grad():
        for c in range(3):
            logits, value = model(obs, c)
            ref_logits, ref_value = reference_forward(model, obs, c)
            torch.testing.assert_close(logits, ref_logits, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(value, ref_value, rtol=1e-4, atol=1e-5)


def test_fast_gradients_equal_the_plain_eq_3_1():
    # the trainable column's gradients through the fast paths (conv1's symmetric pad done by the conv, conv2's
    # asymmetric pad in the kernel, conv3 as a matrix product, the concatenated adapters) match the plain layers'
    torch.manual_seed(5)
    model = PNN(ATARI, 6, 3, alpha_init=0.5)
    obs = atari_batch()
    params = model.trainable_parameters()
    grads = []
    for forward in (lambda: model(obs), lambda: reference_forward(model, obs, 2)):
        logits, value = forward()
        grads.append(torch.autograd.grad((logits ** 2).sum() + value.sum(), params))
    for (name, _), fast, plain in zip([(n, p) for n, p in model.named_parameters() if p.requires_grad], *grads):
        torch.testing.assert_close(fast, plain, rtol=1e-4, atol=1e-6, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("pad,stride,kernel", [((2, 2, 2, 2), 4, 8), ((0, 0, 0, 0), 1, 3), ((1, 2, 1, 2), 2, 4),
                                               ((2, 1, 2, 1), 2, 4), ((2, 0, 1, 3), 3, 3), ((0, 3, 2, 0), 1, 5)])
def test_layer_padding_equals_zero_pad_then_conv(pad, stride, kernel):
    # PNNBlock.layer (a symmetric pad done by the conv itself, an asymmetric one moved into the kernel): bitwise
    # equal to the thesis's ZeroPad2d + Conv2d on CPU
    torch.manual_seed(6)
    block = PNNBlock(lambda: torch.nn.Conv2d(8, 16, kernel, stride), [], True,
                     0.01, 1.0, pad)
    x = torch.relu(torch.randn(5, 8, 21, 21)).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        fast = block.layer(block.W.weight, block.W.bias, x)
        plain = block.W(torch.nn.functional.pad(x, pad))
    assert fast.shape == plain.shape
    assert torch.equal(fast, plain)


@pytest.mark.parametrize("in_hw,pad,kernel", [(8, (0, 0, 0, 0), 8), (11, (0, 0, 0, 0), 11), (9, (0, 1, 0, 1), 10)])
def test_whole_input_kernel_equals_zero_pad_then_conv(in_hw, pad, kernel):
    # the kernel that covers its whole input (MinAtar's fully connected 8x8, Atari conv3 11x11) is computed as a
    # matrix product: the same output and gradients as ZeroPad2d + Conv2d, up to float summation order
    torch.manual_seed(7)
    block = PNNBlock(lambda: torch.nn.Conv2d(16, 32, kernel, 1), [], True,
                     0.01, 1.0, pad)
    x = torch.relu(torch.randn(6, 16, in_hw, in_hw)).contiguous(memory_format=torch.channels_last).requires_grad_()
    fast = block.layer(block.W.weight, block.W.bias, x)
    plain = block.W(torch.nn.functional.pad(x, pad))
    assert fast.shape == plain.shape == (6, 32, 1, 1)
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
    grads = [torch.autograd.grad((out ** 2).sum(), (x, block.W.weight)) for out in (fast, plain)]
    for fast_grad, plain_grad in zip(*grads):
        torch.testing.assert_close(fast_grad, plain_grad, rtol=1e-4, atol=1e-5)
