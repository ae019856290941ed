#!/usr/bin/env python3
"""PyTorch twin of `benches/learner.rs` (groups state, image64, image224, act), for issue #6.

It times the same work on the same networks as the Rust bench, so that the two outputs can be
put side by side and divided:

- the networks of `src/rl/nets.rs` with the defaults of `src/rl/config.rs`: the state net
  s(6) → 100 → 50 → 51; the image net, eight 3×3 padding-1 convolutions of widths
  base·2^i capped (default base 8, cap 32, strides 2,2,2,1,2,1,1,1; the paper's base 16, cap
  2048, strides 2,1,2,1,2,1,2,2) → flatten (c, y, x) → 100 → 50 → 51 plus the auxiliary head
  50 → 6; the mixed net (CNN → 64 and state → 64, concatenated → 100 → 50 → 51, aux head).
  Every hidden block is Linear/Conv → ReLU → norm (LayerNorm by default, as hbl's: GroupNorm
  with one group on convolutions; or BatchNorm, the paper's; or none); the heads are bare
  Linear layers.
  Weights use PyTorch's default init, which is the rule nets.rs copies (U(±1/√fan_in)).
  BatchNorm eps 1e-5 and momentum 0.1, as burn's.
- one "update" as `Ddqn::update_net` (src/rl/ddqn.rs): sample a minibatch of network 0's
  transitions from a replay of 2000 random transitions in episodes of 50 (as `filled`),
  gather its states and uint8 HWC frames (s and s′) and turn the frames into float [0, 1]
  first-layer input; van Hasselt targets from the online net in eval mode (running BatchNorm
  statistics) and the target net on s′ (no grad); the training forward on s, gather of Q(s, a),
  Huber (δ 1) or MSE loss plus aux_weight · MSE of the auxiliary state head; backward;
  gradient clipping to L2 norm 10 *per parameter tensor* (what burn's `GradientClipping::Norm`
  does inside the optimiser: each tensor's gradient is clipped on its own); Adam (β 0.9,
  0.999, ε 1e-5 as burn's default, lr 5e-4); the soft target update θ̄ ← (1−τ)θ̄ + τθ on the
  parameters *and* the BatchNorm running statistics; the loss, aux loss, mean and max of
  Q(s, a) read back as Python floats (the Rust update returns them as `UpdateStats`).
- "act": `Ddqn::act` on 8 observations: stack the 8 state vectors and uint8 HWC frames, convert
  the frames, forward the online net in eval mode, argmax per row to Python ints.
- timing: the Rust bench's `rate` helper, one warm-up call, then calls until a budget (3 s; 1 s
  for the paper's 224 px net) has passed and at least `min_iters` calls ran, reported as
  calls/s over the whole loop; the median of the single calls is printed after it.

Differences that do not change the work: frames become [B, C, H, W] floats (PyTorch's
convolution input) where hbl writes the first convolution's im2col patches directly
(`frames_to_patches`); hbl's `.valid()` copies of the online network (burn's inference-device
twin) have no PyTorch counterpart: the online network is switched to eval mode instead.

Run (2 intra-op threads by default, as the Rust bench on this 2-core machine):

    scripts/bench-torch.sh                     # every group, about 2 minutes
    scripts/bench-torch.sh image64             # only groups whose name contains the word
    scripts/bench-torch.sh --quick             # short budget, for checking the script
    scripts/bench-torch.sh --params-only       # parameter counts vs hbl's, no timing
    python3 benches/torch_learner.py --threads 1 state

Run it on an otherwise idle machine: with the default OpenMP wait policy, PyTorch's 2 threads
stall at every parallel region while another process holds a core (on this machine, with a Rust
bench running beside it, a state-net update took ~100× longer with 2 threads than with 1).
`OMP_WAIT_POLICY=passive` (set in the environment, before Python starts) or `--threads 1` make
such runs usable; the header prints the load average at the start.

Output lines use the Rust bench's names and units ("updates/s", "ms/update", "ms per batched
forward of 8"). The Rust bench's updates/s are those of its training call, which runs the two
image networks' steps at once on the two cores; its "one net alone" figure is the same work as
one update here (PyTorch spreads each operator over both cores instead). A table of parameter counts,
PyTorch's against hbl's (computed from the construction rules of nets.rs), closes the output;
the script exits with status 1 when they differ.
"""

import argparse
import copy
import os
import statistics
import sys
import time
import warnings
from dataclasses import dataclass, field, replace

warnings.filterwarnings("ignore", message="Failed to initialize NumPy")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

STATE_DIM = 6  # `spec(6, 51)` in benches/learner.rs
N_ACTIONS = 51


# ----------------------------------------------------------------------------- configuration


@dataclass
class NetConfig:
    """`NetConfig` of src/rl/config.rs, defaults included."""

    hidden: list = field(default_factory=lambda: [100, 50])
    cnn_base_width: int = 8
    cnn_max_width: int = 32
    cnn_strides: list = field(default_factory=lambda: [2, 2, 2, 1, 2, 1, 1, 1])
    branch_width: int = 64
    norm: str = "layer"  # layer (hbl's default) | batch (the paper's) | none
    aux_weight: float = 1.0


@dataclass
class DdqnConfig:
    """The fields of `DdqnConfig` that an update reads (target: van Hasselt, optimiser: Adam)."""

    net: NetConfig = field(default_factory=NetConfig)
    loss: str = "huber"  # huber | mse
    huber_delta: float = 1.0
    learning_rate: float = 5e-4
    grad_clip_norm: float = 10.0  # 0: none
    gamma: float = 0.99
    batch_size: int = 64
    tau: float = 0.005


def paper_config():
    """`DdqnConfig::paper()`."""
    return DdqnConfig(
        net=NetConfig(
            hidden=[100, 50],
            cnn_base_width=16,
            cnn_max_width=2048,
            cnn_strides=[2, 1, 2, 1, 2, 1, 2, 2],
            branch_width=50,
            norm="batch",
        ),
        loss="mse",
        learning_rate=5e-5,
        grad_clip_norm=0.0,
        batch_size=32,
        tau=0.001,
    )


def cnn_widths(net):
    return [min(net.cnn_base_width * (1 << min(i, 30)), net.cnn_max_width) for i in range(len(net.cnn_strides))]


def conv_out(side, stride):
    return (max(side, 1) - 1) // max(stride, 1) + 1


def cnn_output_side(side, strides):
    for s in strides:
        side = conv_out(side, s)
    return side


# ----------------------------------------------------------------------------- networks


def norm_layer(norm, c, conv):
    if norm == "batch":
        return nn.BatchNorm2d(c) if conv else nn.BatchNorm1d(c)
    if norm == "layer":
        return nn.GroupNorm(1, c) if conv else nn.LayerNorm(c)
    return nn.Identity()


def fc_block(d_in, d_out, norm):
    return nn.Sequential(nn.Linear(d_in, d_out), nn.ReLU(), norm_layer(norm, d_out, False))


def conv_block(c_in, c_out, stride, norm):
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), nn.ReLU(), norm_layer(norm, c_out, True)
    )


class QNet(nn.Module):
    """`QNet` of src/rl/nets.rs: kind state | image | mixed."""

    def __init__(self, kind, net, state_dim, n_actions, image=None):
        super().__init__()
        self.kind = kind
        has_image = kind != "state"
        convs, features = [], 0
        if has_image:
            c, h, w = image
            c_in = c
            for c_out, stride in zip(cnn_widths(net), net.cnn_strides):
                convs.append(conv_block(c_in, c_out, stride, net.norm))
                c_in = c_out
            features = c_in * cnn_output_side(h, net.cnn_strides) * cnn_output_side(w, net.cnn_strides)
        self.convs = nn.Sequential(*convs)
        if kind == "mixed":
            self.image_branch = fc_block(features, net.branch_width, net.norm)
            self.state_branch = fc_block(state_dim, net.branch_width, net.norm)
            width = 2 * net.branch_width
        else:
            self.image_branch = self.state_branch = None
            width = state_dim if kind == "state" else features
        hidden = []
        for h in net.hidden:
            hidden.append(fc_block(width, h, net.norm))
            width = h
        self.hidden = nn.Sequential(*hidden)
        self.q_head = nn.Linear(width, n_actions)
        self.aux_head = nn.Linear(width, state_dim) if has_image and net.aux_weight > 0 else None

    def forward(self, state, image):
        if self.kind == "state":
            x = state
        else:
            f = self.convs(image).flatten(1)  # (c, y, x) order, as nets.rs flattens
            if self.kind == "image":
                x = f
            else:
                x = torch.cat([self.image_branch(f), self.state_branch(state)], 1)
        x = self.hidden(x)
        aux = self.aux_head(x) if self.aux_head is not None else None
        return self.q_head(x), aux


def torch_param_count(model):
    return sum(p.numel() for p in model.parameters())


def rust_param_count(kind, net, state_dim, n_actions, image=None):
    """Parameters of hbl's `QNet::new(kind, net, state_dim, n_actions, image)`, counted from the
    construction rules of src/rl/nets.rs (not from the PyTorch model): `linear` d_in·d_out +
    d_out; `conv_block` c_out·c_in·9 + c_out; each norm (BatchNorm gamma and beta, LayerNorm
    gamma and beta, GroupNorm(1, C) affine) 2·C; NormKind::None 0. Running statistics are
    buffers, not parameters (2·C more floats per BatchNorm, which the soft update also mixes).

    By hand, for the nets of this bench (6 state values, 51 actions, 3 channels):
      state net (default [100, 50], Batch or Layer norm): 700 + 200 + 5050 + 100 + 2601 = 8 651
      state net [256, 256]: 1 792 + 512 + 65 792 + 512 + 13 107                  = 81 715
      image 64 px default: convs 240 + 1 200 + 4 704 + 5·9 312 = 52 704; features 32·4·4 = 512;
        512→100 51 300 + 200; 100→50 5 150; q 2 601; aux 306               → 112 261
      image 64 px, no norm: 112 261 − 2·(8+16+32·6) − 2·150                  → 111 529
      mixed 64 px default: 52 704 + 512→64 32 960 + 6→64 576 + 128→100 13 100 + 5 150
        + 2 601 + 306                                                         → 107 397
      image 64 px base 16, cap 64, paper strides: convs 209 088; features 64·2·2 = 256;
        25 900 + 5 150 + 2 601 + 306                                          → 243 045
      image 224 px default: features 32·14·14 = 6 272; 52 704 + 627 500 + 5 150 + 2 601
        + 306                                                                  → 688 261
      image 224 px paper (cap 2048): convs 25 176 960; features 2048·7·7 = 100 352;
        10 035 500 + 5 150 + 2 601 + 306                                      → 35 220 517
    """
    norm = 0 if net.norm == "none" else 1

    def lin(i, o):
        return i * o + o

    def fc(i, o):
        return lin(i, o) + norm * 2 * o

    total, features = 0, 0
    if kind != "state":
        c, h, w = image
        c_in = c
        for c_out in cnn_widths(net):
            total += c_out * c_in * 9 + c_out + norm * 2 * c_out
            c_in = c_out
        features = c_in * cnn_output_side(h, net.cnn_strides) * cnn_output_side(w, net.cnn_strides)
    if kind == "mixed":
        total += fc(features, net.branch_width) + fc(state_dim, net.branch_width)
        width = 2 * net.branch_width
    else:
        width = state_dim if kind == "state" else features
    for hd in net.hidden:
        total += fc(width, hd)
        width = hd
    total += lin(width, n_actions)
    if kind != "state" and net.aux_weight > 0:
        total += lin(width, state_dim)
    return total


# ----------------------------------------------------------------------------- learner


def float_buffers(model):
    return [b for b in model.buffers() if b.is_floating_point()]


class Learner:
    """Online network 0 of `Ddqn`, its target, its Adam state and its share of the replay."""

    def __init__(self, cfg, kind, px, transitions, seed, opts, channels=3):
        torch.manual_seed(seed)
        self.cfg, self.kind, self.opts = cfg, kind, opts
        self.image = (channels, px, px) if px else None
        # The replay stays in CPU memory, as hbl's ring does; minibatches move to the device.
        self.dev = torch.device(opts.device)
        self.online = QNet(kind, cfg.net, STATE_DIM, N_ACTIONS, self.image).to(self.dev)
        if opts.channels_last and px:
            self.online = self.online.to(memory_format=torch.channels_last)
        self.online.train()
        self.target = copy.deepcopy(self.online).eval().requires_grad_(False)
        self.params = list(self.online.parameters())
        adam = {"default": {}, "foreach": {"foreach": True}, "fused": {"fused": True}}[opts.adam]
        self.optim = torch.optim.Adam(self.params, lr=cfg.learning_rate, betas=(0.9, 0.999), eps=1e-5, **adam)
        # Soft update lists: parameters and BatchNorm running statistics (not the int counter).
        self.mix_dst = list(self.target.parameters()) + float_buffers(self.target)
        self.mix_src = self.params + float_buffers(self.online)
        self.gen = torch.Generator().manual_seed(seed + 1)
        self._fill(transitions, channels, px)

    # Replay: `filled` of benches/learner.rs, episodes of 50, s′ shared with the next step's s,
    # episode t // 50 to network (t // 50) mod 2, terminal at t % 50 == 49 (bootstrap 0).
    def _fill(self, n, channels, px):
        g = self.gen
        n_obs = 1 + n + n // 50
        self.states = torch.rand(n_obs, STATE_DIM, generator=g) * 2 - 1
        self.frames = (
            torch.randint(0, 256, (n_obs, px, px, channels), dtype=torch.uint8, generator=g) if px else None
        )
        obs, nxt_id, t_obs, t_next, t_boot = 0, 1, [], [], []
        for t in range(n):
            nxt = nxt_id
            nxt_id += 1
            end = t % 50 == 49
            if (t // 50) % 2 == 0:
                t_obs.append(obs)
                t_next.append(nxt)
                t_boot.append(0.0 if end else self.cfg.gamma)
            if end:
                obs = nxt_id
                nxt_id += 1
            else:
                obs = nxt
        m = len(t_obs)
        self.t_obs = torch.tensor(t_obs)
        self.t_next = torch.tensor(t_next)
        self.t_boot = torch.tensor(t_boot)
        self.t_action = torch.randint(0, N_ACTIONS, (m,), generator=g)
        self.t_reward = torch.rand(m, generator=g) * 2 - 1

    def to_input(self, frames_u8):
        """uint8 [B, H, W, C] → float [B, C, H, W] in [0, 1] (hbl: `frames_to_patches`)."""
        fmt = torch.channels_last if self.opts.channels_last else torch.contiguous_format
        return frames_u8.permute(0, 3, 1, 2).to(torch.float32, memory_format=fmt).div_(255.0)

    def update(self):
        cfg, b = self.cfg, self.cfg.batch_size
        # sample_batch + fill_batch
        i = torch.randint(0, len(self.t_obs), (b,), generator=self.gen)
        o, nx = self.t_obs[i], self.t_next[i]
        dev = self.dev
        s, s2 = self.states[o].to(dev), self.states[nx].to(dev)
        img = img2 = None
        if self.frames is not None:
            img, img2 = self.to_input(self.frames[o].to(dev)), self.to_input(self.frames[nx].to(dev))
        actions, rewards, boots = self.t_action[i].to(dev), self.t_reward[i].to(dev), self.t_boot[i].to(dev)
        # targets: van Hasselt, online (running statistics) chooses, its target values.
        with torch.no_grad():
            self.online.eval()
            q_online, _ = self.online(s2, img2)
            self.online.train()
            q_target, _ = self.target(s2, img2)
            best = q_online.argmax(1, keepdim=True)  # first maximum on ties, as argmax_rows
            y = rewards + boots * q_target.gather(1, best).squeeze(1)
        # training forward, loss, backward
        q, aux = self.online(s, img)
        q_sa = q.gather(1, actions.unsqueeze(1)).squeeze(1)
        if cfg.loss == "huber":
            q_loss = F.huber_loss(q_sa, y, delta=cfg.huber_delta)
        else:
            q_loss = F.mse_loss(q_sa, y)
        loss, aux_loss = q_loss, None
        if aux is not None:
            aux_loss = F.mse_loss(aux, s)
            loss = q_loss + cfg.net.aux_weight * aux_loss
        stats = (
            q_loss.item(),
            aux_loss.item() if aux_loss is not None else 0.0,
            q_sa.detach().mean().item(),
            q_sa.detach().max().item(),
        )
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip_norm > 0:
            self.clip()
        self.optim.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.mix_dst, self.mix_src, cfg.tau)
        return stats

    def clip(self):
        grads = [p.grad for p in self.params if p.grad is not None]
        if self.opts.clip == "global":
            torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip_norm)
            return
        # burn's clip_by_norm on each tensor: g · min(1, max / (‖g‖ + min_positive)).
        norms = torch._foreach_norm(grads)
        torch._foreach_add_(norms, torch.finfo(torch.float32).tiny)
        torch._foreach_reciprocal_(norms)
        torch._foreach_mul_(norms, self.cfg.grad_clip_norm)
        torch._foreach_clamp_max_(norms, 1.0)
        torch._foreach_mul_(grads, norms)

    def act(self, obs):
        """`Ddqn::act`: greedy actions of online network 0 for a list of (state, frame)."""
        with torch.inference_mode():
            self.online.eval()
            state = torch.stack([st for st, _ in obs]).to(self.dev) if self.kind != "image" else None
            img = self.to_input(torch.stack([fr for _, fr in obs]).to(self.dev)) if self.image else None
            q, _ = self.online(state, img)
            actions = q.argmax(1).tolist()
            self.online.train()
        return actions


# ----------------------------------------------------------------------------- timing


def rate(budget, min_iters, f):
    """`rate` of benches/learner.rs: one warm-up call, then calls until `budget` seconds have
    passed and at least `min_iters` ran; returns (calls/s over the loop, median call in s)."""
    f()
    SYNC()
    times = []
    start = time.perf_counter()
    while len(times) < min_iters or time.perf_counter() - start < budget:
        t0 = time.perf_counter()
        f()
        SYNC()
        times.append(time.perf_counter() - t0)
    return len(times) / (time.perf_counter() - start), statistics.median(times)


PARAMS = []  # (name, torch, rust)
# Called after each timed call: on a GPU it waits for the queued kernels (set in main).
SYNC = lambda: None  # noqa: E731


def record_params(name, learner, cfg, kind, px):
    image = (3, px, px) if px else None
    PARAMS.append((name, torch_param_count(learner.online), rust_param_count(kind, cfg.net, STATE_DIM, N_ACTIONS, image)))


def updates_per_s(name, cfg, kind, px, budget, min_iters, opts):
    d = Learner(cfg, kind, px, 0 if opts.params_only else 2000, opts.seed, opts)
    record_params(name, d, cfg, kind, px)
    if not opts.params_only:
        r, med = rate(opts.scale(budget), opts.iters(min_iters), d.update)
        print(f"{name:<50} {r:>8.1f} updates/s {1e3 / r:>9.3f} ms/update   (median {1e3 * med:.3f} ms)", flush=True)


def act_latency(name, cfg, kind, px, budget, min_iters, opts):
    d = Learner(cfg, kind, px, 10, opts.seed, opts)
    record_params(name, d, cfg, kind, px)
    if opts.params_only:
        return
    g = torch.Generator().manual_seed(4)
    obs = [
        (
            torch.rand(STATE_DIM, generator=g) * 2 - 1,
            torch.randint(0, 256, (px, px, 3), dtype=torch.uint8, generator=g) if px else None,
        )
        for _ in range(8)
    ]
    r, med = rate(opts.scale(budget), opts.iters(min_iters), lambda: d.act(obs))
    print(f"{name:<44} {1e3 / r:>9.3f} ms per batched forward of 8   (median {1e3 * med:.3f} ms)", flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("filter", nargs="?", help="run only groups whose name contains this word (state, image64, image224, act)")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="0.3 s budgets, 1 timed call minimum: checks the script, not a measurement")
    p.add_argument("--budget", type=float, default=None, help="seconds per line instead of the Rust bench's 3 (1 for the paper net)")
    p.add_argument("--params-only", action="store_true", help="build the nets and print parameter counts, no timing")
    p.add_argument("--clip", choices=["per-tensor", "global"], default="per-tensor",
                   help="per-tensor: each gradient clipped to norm 10 on its own (burn); global: clip_grad_norm_")
    p.add_argument("--adam", choices=["default", "foreach", "fused"], default="default", help="torch.optim.Adam implementation")
    p.add_argument("--channels-last", action="store_true", help="run the CNN in channels_last (NHWC) memory format")
    p.add_argument("--device", default="cpu",
                   help="cpu (default) or cuda[:N]: where the networks run (every timed call waits for the GPU's queued work)")
    opts = p.parse_args()

    torch.set_num_threads(opts.threads)
    if opts.device.startswith("cuda"):
        global SYNC
        dev = torch.device(opts.device)
        SYNC = lambda: torch.cuda.synchronize(dev)  # noqa: E731
    torch.manual_seed(opts.seed)
    if opts.quick:
        opts.scale = lambda b: 0.3 if opts.budget is None else opts.budget
        opts.iters = lambda n: 1
    else:
        opts.scale = lambda b: b if opts.budget is None else opts.budget
        opts.iters = lambda n: n
    want = lambda g: opts.filter is None or opts.filter in g  # noqa: E731
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"PyTorch {torch.__version__} {opts.device}, {torch.get_num_threads()} intra-op threads"
        f" (clip {opts.clip}, Adam {opts.adam}, {'channels_last' if opts.channels_last else 'NCHW'};"
        f" OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY', 'unset')}, load average {load:.2f})",
        flush=True,
    )

    state = DdqnConfig(batch_size=64)
    image = DdqnConfig(batch_size=32)
    paper_image = replace(paper_config(), batch_size=32)

    if want("state"):
        updates_per_s("state net (default 100-50, batch 64)", state, "state", None, 3, 20, opts)
        updates_per_s("state net (paper config, batch 64)", replace(paper_config(), batch_size=64), "state", None, 3, 20, opts)
        batch = replace(state, net=replace(state.net, norm="batch"))
        updates_per_s("state net (BatchNorm, batch 64)", batch, "state", None, 3, 20, opts)
        wide = replace(state, net=replace(state.net, hidden=[256, 256]))
        updates_per_s("state net (256-256, batch 64)", wide, "state", None, 3, 20, opts)
    if want("image64"):
        updates_per_s("image net 64px (default: base 8, cap 32, batch 32)", image, "image", 64, 3, 5, opts)
        updates_per_s("mixed net 64px (default, batch 32)", image, "mixed", 64, 3, 5, opts)
        for label, norm in [("image net 64px (BatchNorm)", "batch"), ("image net 64px (default, no norm)", "none")]:
            updates_per_s(label, replace(image, net=replace(image.net, norm=norm)), "image", 64, 3, 5, opts)
        wide = replace(image, net=replace(image.net, cnn_base_width=16, cnn_max_width=64, cnn_strides=[2, 1, 2, 1, 2, 1, 2, 2]))
        updates_per_s("image net 64px (base 16, cap 64, paper strides)", wide, "image", 64, 3, 3, opts)
    if want("image224"):
        updates_per_s("image net 224px (default, batch 32)", image, "image", 224, 3, 2, opts)
        updates_per_s("image net 224px (paper: cap 2048, batch 32)", paper_image, "image", 224, 1, 1, opts)
    if want("act"):
        act_latency("act latency, 8 envs, state net", state, "state", None, 3, 5, opts)
        act_latency("act latency, 8 envs, image 64px", image, "image", 64, 3, 5, opts)
        act_latency("act latency, 8 envs, image 224px (default)", image, "image", 224, 3, 5, opts)

    if PARAMS:
        print("\nparameters (PyTorch model vs hbl QNet::new, from nets.rs's construction rules):")
        bad = 0
        for name, t, r in PARAMS:
            ok = "ok" if t == r else "MISMATCH"
            bad += t != r
            print(f"  {name:<50} torch {t:>11,}   hbl {r:>11,}   {ok}")
        if bad:
            sys.exit(1)


if __name__ == "__main__":
    main()
