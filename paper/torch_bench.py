#!/usr/bin/env python3
"""PyTorch twin of the Rust micro-benchmarks of one NLBAC update and one NODE
training step, for timing the two side by side on the same machine.

What it measures (mirrors `experiments/bench.rs`, the "update" and "node"
benchmarks, with the same labels and the same output format):

- `nlbac update (batch 256, no NODE step)`: one update of
  `NlbacAgent::update` (src/algo/nlbac/agent.rs) at batch 256, hidden 256,
  with the default `NlbacConfig` (the reference hyperparameters of
  ../shared/spec/nlbac.md): critic targets, critic step, Lyapunov step,
  reparameterised samples of the primary and backup policies, SAC losses with
  the just-updated critic, the primary's then the backup's constraint part
  (two Euler steps of the NODE each, CBF/CLF hinged expectations, multiplier
  and penalty updates), both policy steps, both temperature steps and the
  Polyak updates. Like bench.rs, the update counter skips the multiples of
  10, so no update includes a NODE step.
- `NODE training step (32768 samples)`: `NlbacAgent::node_step`: obs -> state,
  one Euler step of the vector field 12-64-64-64-10, MSE against the next
  state, backward, Adam.
- one extra line, `nlbac update, authors' grads (batch 256)`: the same update,
  but the critic, the Lyapunov net and the NODE are NOT frozen inside the
  policy losses, so backward also computes their weight gradients (which the
  next zero_grad() throws away), as the authors' PyTorch code does. The Rust
  update freezes them; this line shows what that saves in PyTorch.

Each benchmark: one warm-up call, then 30 timed calls (20 for the NODE step),
`median X ms   IQR [q1, q3]   (n = N)` with bench.rs's quartile rule. After
the timings the script prints the matmul FLOPs of one update and one NODE
step, counted by hand from the shapes and measured with torch.profiler
(`with_flops=True`).

Everything runs on the CPU on one thread (intra-op and inter-op), in float32.
Inputs: a 32768-transition random-action rollout of the car-following
environment (../shared/spec/car_following.md, simulated here in float64 like
bench.rs's `filled_memory`), one 256-row batch and one 32768-row NODE batch
drawn from it once, before timing.

Where the work differs from the Rust benchmark (the same passes, shapes,
optimizer steps and freezing otherwise):
- (Matched since commit e4e4a1f.) PyTorch skips dX of a first layer whose
  input needs no gradient (the critic step, the Lyapunov step, the policy
  trunks, the NODE training step); the Rust fused ops did so too from
  e4e4a1f on, and computed it before: 6.1 MFLOP per update, 50.3 MFLOP per
  NODE step (the 'every dX' column of the FLOP table the script prints).
- Noise comes from torch's generator inside `Normal.rsample()` (the authors'
  idiom, argument validation on), not from precomputed tensors; the same
  five (256, 1) draws per update.
- Freezing is `requires_grad_(False)` on the critic, Lyapunov net and NODE
  around the policy losses (the Rust update runs their forwards on detached
  weights); the targets, L(z) and the rollout actions run under no_grad.
- Adam is torch.optim.Adam (its default single-tensor loop on the CPU); the
  Polyak update is two in-place passes (mul_, add_), Rust's one.
- The dual step is done in Python floats (Rust rounds it to f32): values only.

Run (from the repository root):

    nice -n 10 /work/torchenv/bin/python paper/torch_bench.py [--reps N] [--only NAME] [--no-flops]

NAME is a substring of `update`, `node`, `authors` (as bench.rs's --only).
"""

import argparse
import math
import os
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal

# One thread, set before any parallel work (set_num_interop_threads must come first).
torch.set_num_interop_threads(1)
torch.set_num_threads(1)

# ---------------------------------------------------------------------------
# Sizes and hyperparameters: NlbacConfig::default() (src/algo/nlbac/config.rs),
# AugmentedLagrangianConfig::default() (src/lagrange/mod.rs), the car-following
# AgentSpec (obs 10, action 1 in [-3, 3], Lyapunov input 4, dt 0.02).
# ---------------------------------------------------------------------------
OBS_DIM, ACT_DIM, LYAP_DIM = 10, 1, 4
HIDDEN = 256
BATCH = 256
NODE_HIDDEN = (64, 64, 64)
NODE_BATCH = 32768
DT = 0.02
ACTION_SCALE, ACTION_BIAS = 3.0, 0.0

GAMMA, TAU = 0.99, 0.005
CRITIC_LR = LYAPUNOV_LR = 4e-4
POLICY_LR = ALPHA_LR = 3e-4
NODE_LR = 1e-3
INITIAL_ALPHA = 0.2
TARGET_ENTROPY = -1.0
NODE_UPDATE_INTERVAL = 10
GAMMA_B, CLF_BETA, CBF_MARGIN, DESIRED_GAP = 0.5, 0.15, 4.5, 9.5
# Augmented Lagrangian.
MULT_INTERVAL, LAMBDA_INIT, LAMBDA_MIN, LAMBDA_MAX = 8, 0.0, 0.01, 300.0
PENALTY_INIT, PENALTY_GROWTH, PENALTY_MAX, CLF_RATIO_FLOOR = 1.0, 1.0005, 200.0, 0.002

LOG_STD_MIN, LOG_STD_MAX, TANH_EPS = -20.0, 2.0, 1e-6

# state = obs * OBS_SCALE (positions / 100, velocities / 30 in the observation).
OBS_SCALE = torch.tensor([[100.0, 30.0] * 5], dtype=torch.float32)
# CBFs h = x[i] - x[j] - margin (p3 - p4 and p4 - p5); CLF input [p3, v3, p4, v4].
CBF_PAIRS = ((4, 6), (6, 8))
CLF_SLICE = slice(4, 8)


# ---------------------------------------------------------------------------
# Networks (src/nn/*.rs; the authors' model.py modules): ReLU MLPs built from
# nn.Linear, Xavier-uniform (gain 1, zero bias) except the NODE, which keeps
# PyTorch's default nn.Linear init.
# ---------------------------------------------------------------------------
def xavier_(m):
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight, gain=1.0)
        nn.init.zeros_(m.bias)


def relu_mlp(dims):
    """nn.Sequential of Linear layers with a ReLU after every layer but the last."""
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class TwinQ(nn.Module):
    """Q1, Q2 on [obs, action] (11 -> 256 -> 256 -> 1 each)."""

    def __init__(self):
        super().__init__()
        self.q1 = relu_mlp([OBS_DIM + ACT_DIM, HIDDEN, HIDDEN, 1])
        self.q2 = relu_mlp([OBS_DIM + ACT_DIM, HIDDEN, HIDDEN, 1])
        self.apply(xavier_)

    def forward(self, obs, action):
        xu = torch.cat([obs, action], 1)
        return self.q1(xu), self.q2(xu)


class LyapunovNet(nn.Module):
    """L(z) on z = [p3, v3, p4, v4] (4 -> 256 -> 256 -> 1)."""

    def __init__(self):
        super().__init__()
        self.net = relu_mlp([LYAP_DIM, HIDDEN, HIDDEN, 1])
        self.apply(xavier_)

    def forward(self, z):
        return self.net(z)


class GaussianPolicy(nn.Module):
    """Tanh-squashed Gaussian policy: trunk 10 -> 256 -> 256, heads mean and log_std."""

    def __init__(self):
        super().__init__()
        self.linear1 = nn.Linear(OBS_DIM, HIDDEN)
        self.linear2 = nn.Linear(HIDDEN, HIDDEN)
        self.mean_linear = nn.Linear(HIDDEN, ACT_DIM)
        self.log_std_linear = nn.Linear(HIDDEN, ACT_DIM)
        self.apply(xavier_)

    def forward(self, obs):
        h = F.relu(self.linear1(obs))
        h = F.relu(self.linear2(h))
        log_std = self.log_std_linear(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return self.mean_linear(h), log_std

    def sample(self, obs):
        """(action, log pi(action|obs), deterministic action), reparameterised."""
        mean, log_std = self(obs)
        std = log_std.exp()
        normal = Normal(mean, std)
        x_t = normal.rsample()  # mean + std * eps, eps ~ N(0, 1)
        y_t = torch.tanh(x_t)
        action = y_t * ACTION_SCALE + ACTION_BIAS
        log_prob = normal.log_prob(x_t) - torch.log(ACTION_SCALE * (1 - y_t.pow(2)) + TANH_EPS)
        log_prob = log_prob.sum(1, keepdim=True)
        mean_action = torch.tanh(mean) * ACTION_SCALE + ACTION_BIAS
        return action, log_prob, mean_action


class NeuralODE(nn.Module):
    """Vector field F(x, u, t_in) on [x (10), u (1), t_in (1)] -> dx/dt (10),
    hidden 64-64-64, PyTorch's default init; one explicit Euler step of dt."""

    def __init__(self):
        super().__init__()
        self.net = relu_mlp([OBS_DIM + ACT_DIM + 1, *NODE_HIDDEN, OBS_DIM])

    def forward(self, x, u, t_in):
        return self.net(torch.cat([x, u, t_in], 1))

    def predict(self, x, u, t_in):
        """x(t + dt) = x + dt * F(x, u, t_in) (u and t_in held over the step)."""
        return x + DT * self(x, u, t_in)


def soft_update(target, source, tau):
    """target <- target * (1 - tau) + source * tau, in place."""
    with torch.no_grad():
        for tp, sp in zip(target.parameters(), source.parameters()):
            tp.mul_(1.0 - tau).add_(sp, alpha=tau)


def set_requires_grad(modules, flag):
    for m in modules:
        for p in m.parameters():
            p.requires_grad_(flag)


def finite(value, what):
    """The Rust update checks every loss it reads back (`finite`); so do we."""
    if not math.isfinite(value):
        raise FloatingPointError(f"{what} = {value}")
    return value


# ---------------------------------------------------------------------------
# The agent: NlbacAgent::new / update / node_step.
# ---------------------------------------------------------------------------
class Controller:
    """One constrained SAC controller: policy, its Adam, temperature, multipliers."""

    def __init__(self, n_constraints, with_clf):
        self.policy = GaussianPolicy()
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=POLICY_LR)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=ALPHA_LR)
        self.alpha = INITIAL_ALPHA  # the first update uses 0.2; then exp(log_alpha)
        self.lambdas = [LAMBDA_INIT] * n_constraints  # CBFs first, then the CLF (primary only)
        self.with_clf = with_clf


class Agent:
    def __init__(self):
        # Creation order as NlbacAgent::new: critic, Lyapunov net, primary, backup, NODE.
        self.critic = TwinQ()
        self.critic_target = TwinQ()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=CRITIC_LR)
        self.lyap = LyapunovNet()
        self.lyap_target = LyapunovNet()
        self.lyap_target.load_state_dict(self.lyap.state_dict())
        self.lyap_opt = torch.optim.Adam(self.lyap.parameters(), lr=LYAPUNOV_LR)
        self.primary = Controller(n_constraints=3, with_clf=True)  # 2 CBFs + CLF
        self.backup = Controller(n_constraints=2, with_clf=False)  # the 2 CBFs only
        self.node = NeuralODE()
        self.node_opt = torch.optim.Adam(self.node.parameters(), lr=NODE_LR)
        for t in (self.critic_target, self.lyap_target):
            set_requires_grad([t], False)  # targets are never trained
        self.penalty = PENALTY_INIT  # the shared c
        self.updates = 0

    def node_step_due(self):
        return self.updates % NODE_UPDATE_INTERVAL == 0

    # -- NODE training step (NlbacAgent::node_step -> NeuralOde::train_step) --
    def node_step(self, nb):
        x = nb["obs"] * OBS_SCALE
        x_next = nb["next_obs"] * OBS_SCALE
        pred = self.node.predict(x, nb["action"], nb["t"])
        loss = (pred - x_next).pow(2).mean()
        value = finite(loss.item(), "node_mse")
        self.node_opt.zero_grad()
        loss.backward()
        self.node_opt.step()
        return value

    # -- the constraint part of one controller (NlbacAgent::constraint_part) --
    def constraint_part(self, ctrl, b, x, action):
        k = self.updates
        # Two NODE steps: x1 = NODE(x, a, t) carries the gradient back to a;
        # a1 ~ pi(obs(x1).detach()) is detached; x2 = NODE(x1, a1, t + dt)
        # passes gradient to a through x1.
        x1 = self.node.predict(x, action, b["t"])
        with torch.no_grad():
            a1, _, _ = ctrl.policy.sample(x1.detach() / OBS_SCALE)
        x2 = self.node.predict(x1, a1, b["next_t"])

        expectations = []
        for i, j in CBF_PAIRS:  # relative-degree-2 HOCBF, Phi_2 >= 0
            h0 = x[:, i:i + 1] - x[:, j:j + 1] - CBF_MARGIN  # measured state: no gradient
            h1 = x1[:, i:i + 1] - x1[:, j:j + 1] - CBF_MARGIN
            h2 = x2[:, i:i + 1] - x2[:, j:j + 1] - CBF_MARGIN
            psi_k = h1 - h0 + GAMMA_B * h0
            psi_k1 = h2 - h1 + GAMMA_B * h1
            phi2 = psi_k1 - psi_k + GAMMA_B * psi_k
            expectations.append(F.relu(-phi2).sum() / BATCH)  # hinged mean, g = -Phi_2
        if ctrl.with_clf:  # L(z1) - L(z) + beta L(z) <= 0
            with torch.no_grad():
                l0 = self.lyap(b["lyapunov_input"])
            l1 = self.lyap(x1[:, CLF_SLICE])
            expectations.append(F.relu(l1 - l0 + CLF_BETA * l0).sum() / BATCH)

        # AugmentedLagrangian::assemble: dual step, penalty growth, loss.
        f = [e.item() for e in expectations]
        for fi, name in zip(f, ("cbf_3_4", "cbf_4_5", "clf")):
            finite(fi, name)
        if k % MULT_INTERVAL == 0:
            ctrl.lambdas = [min(max(lam + self.penalty * fi, LAMBDA_MIN), LAMBDA_MAX) for lam, fi in zip(ctrl.lambdas, f)]
        self.penalty = min(self.penalty * PENALTY_GROWTH, PENALTY_MAX)
        c = self.penalty
        loss = None
        for lam, e in zip(ctrl.lambdas[:2], expectations[:2]):
            term = lam * e + c / 2.0 * e * e
            loss = term if loss is None else loss + term
        if ctrl.with_clf and f[2] != 0.0:  # f_clf = 0: the CLF terms are left out
            rho = max(abs((f[0] + f[1]) / 2.0) / abs(f[2]), CLF_RATIO_FLOOR)
            e = expectations[2]
            loss = loss + ctrl.lambdas[2] * rho * e + rho * rho * c / 2.0 * e * e
        return loss

    # -- one update (NlbacAgent::update) --
    def update(self, b, freeze=True):
        """`freeze=True` mirrors the Rust update (critic, Lyapunov net and NODE
        are constants inside the policy losses: no weight gradients computed);
        `freeze=False` lets those gradients be computed, as the authors' code."""
        p, bk = self.primary, self.backup
        # 1. (NODE step: never due here, the benchmark skips those counters.)
        # 2. Targets, without gradients.
        with torch.no_grad():
            a_next, logp_next, _ = p.policy.sample(b["next_obs"])
            q1_t, q2_t = self.critic_target(b["next_obs"], a_next)
            y_q = b["reward"] + b["mask"] * GAMMA * (torch.min(q1_t, q2_t) - p.alpha * logp_next)
            y_l = b["lyapunov_cost"] + b["mask"] * GAMMA * self.lyap_target(b["next_lyapunov_input"])
        # 3. Critic step, then the Lyapunov step.
        q1, q2 = self.critic(b["obs"], b["action"])
        qf1_loss, qf2_loss = F.mse_loss(q1, y_q), F.mse_loss(q2, y_q)
        finite(qf1_loss.item(), "qf1")
        finite(qf2_loss.item(), "qf2")
        self.critic_opt.zero_grad()
        (qf1_loss + qf2_loss).backward()
        self.critic_opt.step()
        lf = F.mse_loss(self.lyap(b["lyapunov_input"]), y_l)
        finite(lf.item(), "lf")
        self.lyap_opt.zero_grad()
        lf.backward()
        self.lyap_opt.step()

        frozen = [self.critic, self.lyap, self.node]
        if freeze:
            set_requires_grad(frozen, False)
        # 4. Reparameterised samples, SAC parts with the just-updated critic.
        pi, logp, _ = p.policy.sample(b["obs"])
        pi_b, logp_b, _ = bk.policy.sample(b["obs"])
        sac_p = (p.alpha * logp - torch.min(*self.critic(b["obs"], pi))).mean()
        sac_b = (bk.alpha * logp_b - torch.min(*self.critic(b["obs"], pi_b))).mean()
        # 5. Constraint parts: primary, then backup (c grows in each).
        x = b["obs"] * OBS_SCALE
        cons_p = self.constraint_part(p, b, x, pi)
        cons_b = self.constraint_part(bk, b, x, pi_b)
        # 6. Policy steps, primary then backup.
        finite(sac_p.item(), "policy_loss_1")
        finite(sac_b.item(), "backup_policy_loss_1")
        loss_p = sac_p + cons_p if cons_p is not None else sac_p
        loss_b = sac_b + cons_b if cons_b is not None else sac_b
        finite(cons_p.item(), "constraint_part")
        finite(cons_b.item(), "backup constraint_part")
        p.policy_opt.zero_grad()
        loss_p.backward()
        p.policy_opt.step()
        bk.policy_opt.zero_grad()
        loss_b.backward()
        bk.policy_opt.step()
        if freeze:
            set_requires_grad(frozen, True)
        # 7. Temperatures, primary then backup.
        for ctrl, lp in ((p, logp), (bk, logp_b)):
            alpha_loss = -(ctrl.log_alpha * (lp + TARGET_ENTROPY).detach()).mean()
            finite(alpha_loss.item(), "alpha_loss")
            ctrl.alpha_opt.zero_grad()
            alpha_loss.backward()
            ctrl.alpha_opt.step()
            ctrl.alpha = ctrl.log_alpha.exp().item()
        # 8. Polyak updates.
        soft_update(self.critic_target, self.critic, TAU)
        soft_update(self.lyap_target, self.lyap, TAU)
        self.updates += 1


# ---------------------------------------------------------------------------
# Data: bench.rs's `filled_memory` (a random-action rollout of 32768 steps,
# episodes of 300 steps), simulated in float64 with episodes run side by side.
# ---------------------------------------------------------------------------
def car_following_step(x, t, u):
    """One env step (../shared/spec/car_following.md) on (E, 10) states."""
    p, v = x[:, 0::2], x[:, 1::2]
    vd = torch.full_like(v, 3.0)
    vd[:, 0] = 3.0 - 4.0 * torch.sin(t)
    a = 4.0 * (vd - v)
    a[:, 1] += torch.where(p[:, 0] - p[:, 1] < 6.5, -20.0 * (p[:, 0] - p[:, 1]), 0.0)
    a[:, 2] += torch.where(p[:, 1] - p[:, 2] < 6.5, -20.0 * (p[:, 1] - p[:, 2]), 0.0)
    a[:, 3] = 0.0
    a[:, 4] += torch.where(p[:, 2] - p[:, 4] < 13.0, -20.0 * (p[:, 2] - p[:, 4]), 0.0)
    a = a * 1.1
    f = torch.stack([v[:, 0], a[:, 0], v[:, 1], a[:, 1], v[:, 2], a[:, 2], v[:, 3], a[:, 3], v[:, 4], a[:, 4]], 1)
    f[:, 7] += u
    return x + DT * f


def filled_memory(n, gen):
    steps = 300
    episodes = -(-n // steps)
    x = torch.tensor([42.0, 0, 34, 0, 26, 0, 18, 0, 10, 0], dtype=torch.float64).repeat(episodes, 1)
    x[:, 1::2] = 3.0 + 0.5 * torch.randn(episodes, 1, generator=gen, dtype=torch.float64)
    x[:, 7] = 3.0
    scale = OBS_SCALE.double()
    rows = {k: [] for k in ("obs", "action", "reward", "lyapunov_cost", "lyapunov_input",
                            "next_lyapunov_input", "next_obs", "mask", "t", "next_t")}
    for k in range(steps):
        t = torch.full((episodes,), k * DT, dtype=torch.float64)
        u = (torch.rand(episodes, generator=gen) * 6.0 - 3.0).double()  # float32 action values
        xn = car_following_step(x, t, u)
        d = xn[:, 4] - xn[:, 6]
        rows["obs"].append(x / scale)
        rows["action"].append(u[:, None])
        rows["reward"].append((-0.5 * u * u / 300.0 + torch.where((d - 9.5).abs() < 0.5, 2.0, 0.0))[:, None])
        rows["lyapunov_cost"].append((d - DESIRED_GAP).abs()[:, None])
        rows["lyapunov_input"].append(x[:, 4:8])
        rows["next_lyapunov_input"].append(xn[:, 4:8])
        rows["next_obs"].append(xn / scale)
        rows["mask"].append(torch.ones(episodes, 1, dtype=torch.float64))
        rows["t"].append(t[:, None])
        rows["next_t"].append(t[:, None] + DT)
        x = xn
    # Episode-major order (episode 0's 300 steps, then episode 1's, ...), first n rows, float32.
    return {k: torch.stack(v, 1).reshape(episodes * steps, -1)[:n].float().contiguous() for k, v in rows.items()}


def gather(memory, idx):
    return {k: v[idx].contiguous() for k, v in memory.items()}


# ---------------------------------------------------------------------------
# Timing, as bench.rs's `time` and `quartiles`.
# ---------------------------------------------------------------------------
def quartiles(v):
    v = sorted(v)
    q = lambda p: v[math.floor((len(v) - 1) * p + 0.5)]  # Rust's f64::round (half away from zero)
    return q(0.5), q(0.25), q(0.75)


def time_it(name, reps, f):
    f()  # warm-up
    t = []
    for _ in range(reps):
        s = time.perf_counter()
        f()
        t.append((time.perf_counter() - s) * 1e3)
    med, q1, q3 = quartiles(t)
    print(f"{name:<42} median {med:9.3f} ms   IQR [{q1:.3f}, {q3:.3f}]   (n = {reps})", flush=True)


# ---------------------------------------------------------------------------
# Matmul FLOPs: by hand from the shapes, and measured with torch.profiler.
# ---------------------------------------------------------------------------
POLICY = [(OBS_DIM, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, ACT_DIM), (HIDDEN, ACT_DIM)]
Q_HEAD = [(OBS_DIM + ACT_DIM, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, 1)]
LYAP = [(LYAP_DIM, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, 1)]
NODE = [(OBS_DIM + ACT_DIM + 1, NODE_HIDDEN[0]), (NODE_HIDDEN[0], NODE_HIDDEN[1]),
        (NODE_HIDDEN[1], NODE_HIDDEN[2]), (NODE_HIDDEN[2], OBS_DIM)]


def pass_flops(layers, rows, backward=False, weights=False, input_grad=False, every_dx=False):
    """Matmul FLOPs of one pass of a net over `rows` rows: the forward x W^T
    (2 rows in out per layer); with `backward`, dX = G W for every layer but
    the first, and for the first when `input_grad` (or `every_dx`, the Rust
    ops' rule before commit e4e4a1f: always dX); dW = G^T x when `weights`."""
    total = 0
    for i, (a, b) in enumerate(layers):
        mm = 2 * rows * a * b
        total += mm
        if backward:
            if i > 0 or input_grad or every_dx:
                total += mm
            if weights:
                total += mm
    return total


def update_flops(freeze=True, every_dx=False):
    """Hand count of one update's matmuls, pass by pass (see Agent.update)."""
    B = BATCH
    tr = dict(backward=True, weights=True, every_dx=every_dx)  # a trained net
    fz = dict(backward=True, weights=not freeze, input_grad=True, every_dx=every_dx)  # frozen in the policy loss
    n = 0
    n += pass_flops(POLICY, B)                    # target: pi_p(s'), no grad
    n += 2 * pass_flops(Q_HEAD, B)                # target: Q1', Q2'
    n += pass_flops(LYAP, B)                      # target: L'(z')
    n += 2 * pass_flops(Q_HEAD, B, **tr)          # critic step
    n += pass_flops(LYAP, B, **tr)                # Lyapunov step
    n += 2 * pass_flops(POLICY, B, **tr)          # pi_p(s), pi_b(s), backward in the policy steps
    n += 2 * 2 * pass_flops(Q_HEAD, B, **fz)      # SAC parts: Q1, Q2 at (s, a) for both policies
    n += 2 * 2 * pass_flops(NODE, B, **fz)        # two NODE steps per controller
    n += 2 * pass_flops(POLICY, B)                # rollout actions pi(obs(x1)), no grad
    n += pass_flops(LYAP, B)                      # CLF: L(z), no grad (primary only)
    n += pass_flops(LYAP, B, **fz)                # CLF: L(z1)
    return n


def node_flops(every_dx=False):
    return pass_flops(NODE, NODE_BATCH, backward=True, weights=True, every_dx=every_dx)


MATMUL_OPS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul", "aten::linear"}


def profiled_flops(f):
    """Matmul FLOPs torch.profiler reports for one call of f (forward and backward)."""
    from torch.profiler import ProfilerActivity, profile
    # The profiler's backend prints start/stop lines (and a GPU-count error on
    # this CPU-only machine) straight to fd 2; silence them for the call.
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
            f()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return sum(e.flops for e in prof.key_averages() if e.key in MATMUL_OPS and e.flops)


# ---------------------------------------------------------------------------
def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--only", default=None, help="run the benchmarks whose name contains this (update, node, authors)")
    ap.add_argument("--no-flops", action="store_true", help="skip the FLOP counts")
    args = ap.parse_args()
    run = lambda name: args.only is None or args.only in name

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    agent = Agent()
    memory = filled_memory(NODE_BATCH, gen)
    batch = gather(memory, torch.randperm(NODE_BATCH, generator=gen)[:BATCH])
    node_batch = gather(memory, torch.randperm(NODE_BATCH, generator=gen)[:NODE_BATCH])
    print(f"torch {torch.__version__}: intra-op threads {torch.get_num_threads()}, "
          f"inter-op threads {torch.get_num_interop_threads()}", flush=True)

    def one_update(freeze=True):
        if agent.node_step_due():  # as bench.rs: never time a NODE step inside the update
            agent.updates += 1
        agent.update(batch, freeze=freeze)

    if run("update"):
        time_it("nlbac update (batch 256, no NODE step)", args.reps, one_update)
    if run("node"):
        time_it("NODE training step (32768 samples)", min(args.reps, 20), lambda: agent.node_step(node_batch))
    if run("authors"):
        time_it("nlbac update, authors' grads (batch 256)", args.reps, lambda: one_update(freeze=False))

    if not args.no_flops:
        g = 1e9
        print()
        print("matmul FLOPs (forward + backward; GFLOP)        hand, as run   hand, every dX   torch.profiler")
        rows = [
            ("one update, frozen nets (as the Rust update)", update_flops(True), update_flops(True, every_dx=True),
             profiled_flops(lambda: one_update(True))),
            ("one update, authors' grads", update_flops(False), update_flops(False, every_dx=True),
             profiled_flops(lambda: one_update(False))),
            ("one NODE step (32768 samples)", node_flops(), node_flops(every_dx=True),
             profiled_flops(lambda: agent.node_step(node_batch))),
        ]
        for name, hand, every, prof in rows:
            print(f"  {name:<46} {hand / g:9.4f}   {every / g:13.4f}   {prof / g:14.4f}")
        print("  ('as run': PyTorch, and Rust from commit e4e4a1f, skip dX of a first layer whose input"
              " needs no gradient; 'every dX': the Rust fused ops' count before e4e4a1f.)")
        print("  spec (../shared/spec/performance.md): update 1.42, NODE step 1.89")


if __name__ == "__main__":
    sys.exit(main())
