"""The PyTorch peer of `crates/skillrl/benches/stages.rs`: the same operations at the same shapes,
written from reference-spec.md and from skillrl's own modules (so the peer does what skillrl does,
including its shared-conditioning shortcuts, not what the reference code does).

Usage: peer.py --stage NAME [--reps N] [--warmup N] [--threads N]. Prints one JSON line:
{"side": "peer", "stage", "median_ms", "min_ms", "max_ms", "samples", "flops"}.
FLOPs are counted analytically as bench/peer/README.md says; stages.rs counts them the same way.
"""

import argparse
import copy
import json
import math
import statistics
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# Shapes: maze2d (state 4, action 2), skillrl's SkillVaeConfig::default() and the reference's
# denoiser and Q-network (reference-spec.md §2, §3.2, §5.1).
BATCH, HORIZON, OBS, ACT, Z, HIDDEN, LAYERS = 128, 30, 4, 2, 16, 256, 2
BETA_KL, MIN_STD = 0.05, 1e-4
WIDTHS, EMBED, TIME_FEATURES, STEPS = [128, 32, 16, 8], 256, 128, 100
STATES, SAMPLES, SUPPORT = 100, 50, 100
# Episodes replanned at once by the decision stages: a batch, and one (the latency of a decision).
DECISION_EPISODES = {"policy_decision": STATES, "policy_decision_1": 1}
PAIRS = 4096  # encoded (state, latent) pairs the prior batches are drawn from
HALF_LN_2PI = 0.5 * math.log(2 * math.pi)


# ---------------------------------------------------------------- skill VAE (skill/vae.rs)


def two_layer(i, h, o):
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))


class GaussianHead(nn.Module):
    """nn/gaussian.rs: μ and σ heads side by side, σ = softplus + min_std."""

    def __init__(self, i, h, o):
        super().__init__()
        self.mean, self.std = two_layer(i, h, o), two_layer(i, h, o)

    def forward(self, x):
        return self.mean(x), F.softplus(self.std(x)) + MIN_STD


class GaussianMlp(nn.Module):
    """nn/gaussian_mlp.rs: a ReLU trunk, then a GaussianHead."""

    def __init__(self, i, o):
        super().__init__()
        self.trunk, self.head = two_layer(i, HIDDEN, HIDDEN), GaussianHead(HIDDEN, HIDDEN, o)

    def forward(self, x):
        return self.head(F.relu(self.trunk(x)))


def log_prob(dist, x):
    mean, std = dist
    return (-0.5 * ((x - mean) / std) ** 2 - std.log() - HALF_LN_2PI).sum(-1, keepdim=True)


def kl(q, p):
    (qm, qs), (pm, ps) = q, p
    per_dim = ps.log() - qs.log() + (qs**2 + (qm - pm) ** 2) / (2 * ps**2) - 0.5
    return per_dim.sum(-1, keepdim=True)


class SkillVae(nn.Module):
    """Encoder (embedding, BiGRU, final-hidden pooling, Gaussian head), autoregressive decoder,
    conditional prior, world model on a detached z; the loss of SkillVae::loss."""

    def __init__(self):
        super().__init__()
        self.embed = two_layer(OBS, HIDDEN, HIDDEN)
        self.gru = nn.GRU(HIDDEN + ACT, HIDDEN, LAYERS, batch_first=True, bidirectional=True)
        self.head = GaussianHead(2 * HIDDEN, HIDDEN, Z)
        self.decoder = nn.ModuleList(GaussianMlp(OBS + i + Z, 1) for i in range(ACT))
        self.prior = GaussianMlp(OBS, Z)
        self.world_model = GaussianMlp(OBS + Z, OBS)

    def loss(self, states, actions, eps):
        b, h = states.shape[0], HORIZON
        seq, first, outcome = states[:, :h], states[:, 0], states[:, h]
        _, h_n = self.gru(torch.cat([F.relu(self.embed(seq)), actions], 2))
        # h_n is [layers·dirs, B, H]: the top layer's two directions are last.
        posterior = self.head(torch.cat([h_n[-2], h_n[-1]], 1))
        z = posterior[0] + posterior[1] * eps
        z_steps = z.unsqueeze(1).expand(b, h, Z)
        logp = sum(
            log_prob(block(torch.cat([seq, actions[..., :i], z_steps], 2)), actions[..., i : i + 1])
            for i, block in enumerate(self.decoder)
        )
        action_nll = -logp.mean()
        kl_term = kl(posterior, self.prior(first)).mean() / h
        wm_nll = -log_prob(self.world_model(torch.cat([first, z.detach()], 1)), outcome).mean() / h
        return action_nll + BETA_KL * kl_term + wm_nll


# ---------------------------------------------------------------- denoiser (diffusion/denoiser.rs)


class Embedding(nn.Module):
    def __init__(self, i, w):
        super().__init__()
        self.fc1, self.ln1, self.fc2, self.ln2 = nn.Linear(i, w), nn.LayerNorm(w), nn.Linear(w, w), nn.LayerNorm(w)

    def forward(self, x):
        return F.gelu(self.ln2(self.fc2(F.gelu(self.ln1(self.fc1(x))))))


class ResBlock(nn.Module):
    """One FiLM block; fc1 on [x, c] is applied as x·W_x + (c·W_c + b) so the c half is shared."""

    def __init__(self, d):
        super().__init__()
        self.d = d
        self.film, self.cond = nn.Linear(EMBED, 2 * d), nn.Linear(EMBED, d)
        self.fc1, self.fc2, self.norm = nn.Linear(2 * d, d), nn.Linear(d, d), nn.LayerNorm(d)

    def condition_term(self, e_c):
        c = self.norm(self.cond(e_c))
        return F.linear(c, self.fc1.weight[:, self.d :], self.fc1.bias).unsqueeze(1)

    def time_terms(self, e_t):
        film = self.film(e_t)
        return (film[:, : self.d] + 1).unsqueeze(1), film[:, self.d :].unsqueeze(1)

    def forward(self, x, cond, time):
        h = self.norm(F.linear(x, self.fc1.weight[:, : self.d]) + cond)
        h = F.gelu(h * time[0] + time[1])
        return F.gelu(self.norm(self.fc2(h))) + x


def sinusoidal(t, dim):
    half = dim // 2
    freqs = torch.tensor([math.exp(-k * math.log(10000.0) / (half - 1)) for k in range(half)])
    args = t.reshape(-1, 1) * freqs.reshape(1, half)
    return torch.cat([args.sin(), args.cos()], 1)


class Denoiser(nn.Module):
    def __init__(self):
        super().__init__()
        w = WIDTHS
        self.time, self.condition = Embedding(TIME_FEATURES, EMBED), Embedding(OBS, EMBED)
        self.input = nn.Linear(Z, w[0])
        self.down = nn.ModuleList(nn.Linear(a, b) for a, b in zip(w, w[1:]))
        self.up = nn.ModuleList(nn.Linear(b, a) for a, b in zip(w, w[1:]))
        self.level_norms = nn.ModuleList(nn.LayerNorm(d) for d in w)
        dims = w + w[-2::-1] + [w[0]]
        self.blocks = nn.ModuleList(ResBlock(d) for d in dims)
        self.output = nn.Linear(w[0], Z)

    def condition_terms(self, cond, keep=None):
        e_c = self.condition(cond)
        if keep is not None:
            e_c = e_c * keep.unsqueeze(1)
        return [b.condition_term(e_c) for b in self.blocks]

    def time_terms(self, t):
        e_t = self.time(sinusoidal(t, TIME_FEATURES))
        return [b.time_terms(e_t) for b in self.blocks]

    def forward(self, z_t, cond, time):
        """ẑ₀ for z_t [N, M, Z] with condition terms of N rows and time terms of 1 or N rows."""
        levels = len(self.down) + 1

        def run(i, x):
            return self.blocks[i](x, cond[i], time[i])

        x0 = self.input(z_t)
        skips = [run(0, x0)]
        for i in range(1, levels):
            skips.append(run(i, F.gelu(self.level_norms[i](self.down[i - 1](skips[i - 1])))))
        u = skips[-1]
        for k, i in enumerate(reversed(range(levels - 1))):
            u = run(levels + k, F.gelu(self.level_norms[i](self.up[i](u))) + skips[i])
        return self.output(run(2 * levels - 1, u + x0))


class Schedule:
    """The reference's linear β 1e-4 → 0.02 over T = 100 with its ᾱ product from k = 0."""

    def __init__(self):
        beta = [0.0] + [1e-4 + (0.02 - 1e-4) * (k - 1) / (STEPS - 1) for k in range(1, STEPS + 1)]
        beta[0] = beta[1]
        ab = [1.0 - beta[0]]
        for t in range(1, STEPS + 1):
            ab.append(ab[-1] * (1.0 - beta[t]))
        self.beta, self.alpha_bar = beta, ab

    def ddpm(self, t):
        """(c_z, c_x, σ) of the posterior-mean DDPM update t → t − 1, σ² = β, no noise at t = 1."""
        ab_t, ab_p, b = self.alpha_bar[t], self.alpha_bar[t - 1], self.beta[t]
        sigma = 0.0 if t == 1 else math.sqrt(b)
        return math.sqrt(1 - b) * (1 - ab_p) / (1 - ab_t), math.sqrt(ab_p) * b / (1 - ab_t), sigma

    def ddim(self, t, s):
        ab_t, ab_s = self.alpha_bar[t], self.alpha_bar[s]
        c_z = math.sqrt(1 - ab_s) / math.sqrt(1 - ab_t)
        return c_z, math.sqrt(ab_s) - c_z * math.sqrt(ab_t), 0.0


def sample(net, schedule, states, m, sampler):
    """m latents per state, [N·m, Z], grouped by state: DDPM 100 + 5 extra, or DDIM 10 (trailing)."""
    n = states.shape[0]
    cond = net.condition_terms(states)
    z = torch.randn(n, m, Z)
    if sampler == "ddpm105":
        steps = [(t, schedule.ddpm(t)) for t in range(STEPS, 0, -1)] + [(1, schedule.ddpm(1))] * 5
    else:
        ts = [STEPS - (2 * i * STEPS + 10) // 20 for i in range(10)] + [0]
        steps = [(t, schedule.ddim(t, s)) for t, s in zip(ts, ts[1:])]
    for t, (c_z, c_x, sigma) in steps:
        x0 = net(z, cond, net.time_terms(torch.tensor([float(t)])))
        z = c_z * z + c_x * x0
        if sigma > 0:
            z = z + sigma * torch.randn_like(z)
    return z.reshape(n * m, Z)


def adam_step(optim, params, loss, clip=None):
    """Backward and update, with the global gradient norm that skillrl's optimiser reports on
    every step (clipped to `clip` when given); returns the loss, read back."""
    optim.zero_grad(set_to_none=True)
    loss.backward()
    if clip is None:
        nn.utils.get_total_norm([p.grad for p in params])
    else:
        nn.utils.clip_grad_norm_(params, clip)
    optim.step()
    return loss.item()


# ---------------------------------------------------------------- Q-network (q/network.rs, learner.rs)


def branch(i, w):
    return nn.Sequential(nn.Linear(i, w), nn.LayerNorm(w), nn.GELU(), nn.Linear(w, w), nn.LayerNorm(w), nn.GELU())


class QNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.state, self.latent = branch(OBS, 256), branch(Z, 128)
        self.joint, self.joint_norm = nn.Linear(384, 128), nn.LayerNorm(128)
        self.tail = nn.Sequential(nn.Linear(128, 32), nn.LayerNorm(32), nn.GELU(), nn.Linear(32, 1))

    def head(self, x):
        return self.tail(F.gelu(self.joint_norm(x))).squeeze(-1)

    def forward(self, s, z):
        return self.head(self.joint(torch.cat([self.state(s), self.latent(z)], 1)))

    def forward_support(self, s, support):
        """Q(s_i, z_ik) [B, n], the state half of the joint layer once per state."""
        b, n, _ = support.shape
        w = self.joint.weight
        per_state = F.linear(self.state(s), w[:, :256], self.joint.bias)
        per_pair = F.linear(self.latent(support.reshape(b * n, Z)), w[:, 256:]).reshape(b, n, -1)
        return self.head(per_pair + per_state.unsqueeze(1))


class QLearner:
    """Two online nets, Polyak targets, Adam lr 1e-3 with global-norm clip 1; MaxMin target."""

    def __init__(self):
        self.online = [QNet(), QNet()]
        self.target = [copy.deepcopy(q).requires_grad_(False) for q in self.online]
        self.optim = [torch.optim.Adam(q.parameters(), lr=1e-3, eps=1e-8) for q in self.online]

    def update(self, batch):
        s, z, r, disc, done, s_next, support, w = batch
        with torch.no_grad():
            q0, q1 = (t.forward_support(s_next, support) for t in self.target)
            best = torch.minimum(q0, q1).max(1).values
            y = torch.where(done, r, r + disc * best)
        losses, tds = [], []
        for net, optim, target in zip(self.online, self.optim, self.target):
            q = net(s, z)
            tds.append((q - y).detach().numpy())  # the priorities, read back as skillrl does
            losses.append(adam_step(optim, list(net.parameters()), ((q - y) ** 2 * w).mean(), clip=1.0))
            with torch.no_grad():
                torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), 0.005)
        return losses, tds


def decode(vae, states, z):
    """One autoregressive action per row: block i sees the dimensions sampled before it."""
    noise = torch.randn(states.shape[0], ACT)
    cols = []
    for i, block in enumerate(vae.decoder):
        mean, std = block(torch.cat([states, *cols, z], 1))
        cols.append(mean + std * noise[:, i : i + 1])
    return torch.cat(cols, 1)


# ---------------------------------------------------------------- FLOPs (bench/peer/README.md)


def gmlp(i, o):
    return i * HIDDEN + HIDDEN * HIDDEN + 2 * (HIDDEN * HIDDEN + HIDDEN * o)


def decoder_macs():
    return sum(gmlp(OBS + i + Z, 1) for i in range(ACT))


def vae_macs():
    rows, h = BATCH * HORIZON, HIDDEN
    gru = sum(2 * rows * ((h + ACT if l == 0 else 2 * h) * 3 * h + h * 3 * h) for l in range(LAYERS))
    heads = BATCH * 2 * (2 * h * h + h * Z)
    return rows * (OBS * h + h * h) + gru + heads + rows * decoder_macs() + BATCH * (gmlp(OBS, Z) + gmlp(OBS + Z, OBS))


BLOCKS = WIDTHS + WIDTHS[-2::-1] + [WIDTHS[0]]
TIME_MACS = TIME_FEATURES * EMBED + EMBED * EMBED + sum(EMBED * 2 * d for d in BLOCKS)
COND_MACS = OBS * EMBED + EMBED * EMBED + sum(EMBED * d + d * d for d in BLOCKS)
LATENT_MACS = 2 * Z * WIDTHS[0] + sum(2 * d * d for d in BLOCKS) + 2 * sum(a * b for a, b in zip(WIDTHS, WIDTHS[1:]))


def sample_macs(n, m, evals):
    return n * COND_MACS + evals * (TIME_MACS + n * m * LATENT_MACS)


Q_STATE, Q_PAIR = OBS * 256 + 256 * 256 + 256 * 128, Z * 128 + 128 * 128 + 128 * 128 + 128 * 32 + 32


def support_macs(b, n):
    return b * Q_STATE + b * n * Q_PAIR


def flops(stage):
    """2 per MAC; a training step counts 3× its forward (backward ≈ 2× forward)."""
    if stage == "vae_step":
        return 6 * vae_macs()
    if stage.startswith("prior_step_b"):
        return 6 * int(stage[len("prior_step_b") :]) * (TIME_MACS + COND_MACS + LATENT_MACS)
    if stage == "sample_ddpm105":
        return 2 * sample_macs(STATES, SAMPLES, 105)
    if stage == "sample_ddim10":
        return 2 * sample_macs(STATES, SAMPLES, 10)
    if stage == "q_step":
        return 2 * 2 * support_macs(BATCH, SUPPORT) + 6 * 2 * BATCH * (Q_STATE + Q_PAIR)
    if stage == "matmul_1024":
        return 2 * 1024**3
    if stage.startswith("policy_decision"):
        n = DECISION_EPISODES[stage]
        return 2 * (sample_macs(n, SAMPLES, 10) + 2 * support_macs(n, SAMPLES) + n * decoder_macs())
    raise ValueError(stage)


# ---------------------------------------------------------------- stages


def vae_stage():
    vae = SkillVae()
    optim = torch.optim.Adam(vae.parameters(), lr=5e-5, eps=1e-8)
    states = torch.randn(BATCH, HORIZON + 1, OBS)
    actions = torch.randn(BATCH, HORIZON, ACT).clamp(-1, 1)
    params = list(vae.parameters())

    return lambda: adam_step(optim, params, vae.loss(states, actions, torch.randn(BATCH, Z)))


def prior_stage(batch):
    net, schedule = Denoiser(), Schedule()
    optim = torch.optim.Adam(net.parameters(), lr=1e-4, eps=1e-8)
    params = list(net.parameters())
    means, conds = torch.randn(PAIRS, Z), torch.randn(PAIRS, OBS)
    ab = torch.tensor(schedule.alpha_bar, dtype=torch.float64)
    weight = (ab / (1 - ab)).clamp(max=5.0).float()
    signal, noise = ab.sqrt().float(), (1 - ab).sqrt().float()

    def step():
        idx = torch.randint(PAIRS, (batch,))
        z0, cond = means[idx], conds[idx]
        t = torch.randint(1, STEPS + 1, (batch,))
        keep = (torch.rand(batch) >= 0.1).float()
        z_t = z0 * signal[t, None] + torch.randn(batch, Z) * noise[t, None]
        x0 = net(z_t.unsqueeze(1), net.condition_terms(cond, keep), net.time_terms(t.float())).squeeze(1)
        return adam_step(optim, params, (((z0 - x0) ** 2).mean(1) * weight[t]).mean())

    return step


def sample_stage(sampler):
    net, schedule = Denoiser().requires_grad_(False), Schedule()
    states = torch.randn(STATES, OBS)

    def step():
        with torch.inference_mode():
            return sample(net, schedule, states, SAMPLES, sampler).numpy()

    return step


def q_stage():
    learner = QLearner()
    batch = (
        torch.randn(BATCH, OBS),
        torch.randn(BATCH, Z),
        torch.rand(BATCH),
        torch.full((BATCH,), 0.995),
        torch.rand(BATCH) < 0.05,
        torch.randn(BATCH, OBS),
        torch.randn(BATCH, SUPPORT, Z),
        torch.ones(BATCH),
    )
    return lambda: learner.update(batch)


def policy_stage(episodes):
    vae, net, schedule = SkillVae().requires_grad_(False), Denoiser().requires_grad_(False), Schedule()
    q = [QNet().requires_grad_(False), QNet().requires_grad_(False)]
    obs = np.random.default_rng(0).standard_normal((episodes, OBS))

    def step():
        with torch.inference_mode():
            states = torch.from_numpy(obs).float()
            candidates = sample(net, schedule, states, SAMPLES, "ddim10")
            support = candidates.reshape(episodes, SAMPLES, Z)
            score = torch.minimum(q[0].forward_support(states, support), q[1].forward_support(states, support))
            chosen = support[torch.arange(episodes), score.argmax(1)]
            return decode(vae, states, chosen).double().numpy()

    return step


def matmul_stage(n):
    a, b = torch.randn(n, n), torch.randn(n, n)
    return lambda: torch.matmul(a, b)


STAGES = {
    "vae_step": vae_stage,
    "prior_step_b32": lambda: prior_stage(32),
    "prior_step_b128": lambda: prior_stage(128),
    "sample_ddpm105": lambda: sample_stage("ddpm105"),
    "sample_ddim10": lambda: sample_stage("ddim10"),
    "q_step": q_stage,
    "policy_decision": lambda: policy_stage(DECISION_EPISODES["policy_decision"]),
    "policy_decision_1": lambda: policy_stage(DECISION_EPISODES["policy_decision_1"]),
    "matmul_1024": lambda: matmul_stage(1024),
}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stage", required=True, choices=sorted(STAGES))
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(0)
    step = STAGES[a.stage]()
    for _ in range(a.warmup):
        step()
    times = []
    for _ in range(a.reps):
        start = time.perf_counter()
        step()
        times.append((time.perf_counter() - start) * 1e3)
    row = {
        "side": "peer",
        "stage": a.stage,
        "median_ms": statistics.median(times),
        "min_ms": min(times),
        "max_ms": max(times),
        "samples": len(times),
        "flops": flops(a.stage),
        "torch": torch.__version__,
    }
    print(json.dumps(row))


if __name__ == "__main__":
    main()
