"""The authors' NLBAC training loop (car following) on the random numbers of a tape.

Usage:
    REF_DIR=... python run_theirs.py RUN_DIR [--episodes N]

RUN_DIR is what `cargo run --release --example loop_parity -- --out RUN_DIR` wrote: the initial
weights (`init/checkpoint.safetensors`), the tape of every draw (`tape.jsonl`) and our trace
(`ours.jsonl`). This script runs the authors' unmodified `main.py` (REF_DIR's
`NLBAC_SimulatedCarsFollowing_RL_training/Simulated_Car_Following_RL_training`, commit 241348d) as
`__main__` with the README's flags, after patching, from the outside, every place where their loop
draws a random number, so that each draw is taken from the tape instead, role by role in order:

    reset_state     the env state after `env.reset()` (their reset draws the initial speed)
    warmup_action   `action_space.sample()` during the first `start_steps` steps
    acting_noise    the N(0, 1) draw of `Normal.rsample()` in `select_action(_backup)`
    replay_indices  `random.sample(memory.buffer, batch)` of the primary memory
    node_indices    the same for the NODE memory
    update_noise    every `Normal.rsample()` inside `update_parameters`, in call order

and the networks start from our initial weights. No line of their files is changed; the patches
are the functions below (and `device` -> cpu, as `cpu_patch.diff` of the reference kit does). It
writes `RUN_DIR/theirs.jsonl`, the same events as ours (`step` and `update` records; the hinged
expectations and the CLF ratio are read from the locals of their loss functions as those return), and
`RUN_DIR/theirs_info.json` (how far it got, draws left on the tape). A draw that their loop asks
for and the tape does not hold next (wrong role count or shape) stops the run with a message
naming the draw: that is a difference of the loops' schedules, reported by `compare.py`.
"""
import argparse
import collections
import json
import os
import runpy
import sys
import time

REF_CODE = "NLBAC_SimulatedCarsFollowing_RL_training/Simulated_Car_Following_RL_training"
# The README command of the reference run (minus --cuda); max_episodes only sets their save interval.
FLAGS = ["--env-name", "SimulatedCars", "--gamma_b", "0.5", "--max_episodes", "200", "--updates_per_step", "2",
         "--batch_size", "256", "--start_steps", "200"]
# Our checkpoint's network prefixes -> the reference agent's attributes.
NETS = {"policy": "policy", "backup_policy": "backup_policy", "critic": "critic", "critic_target": "critic_target",
        "lyapunov": "lyapunovNet", "lyapunov_target": "lyapunovNet_target", "node": "neural_ode_model"}


class TapeMismatch(Exception):
    """Their loop asked for a draw the tape does not hold next."""


class StopRun(Exception):
    """The requested number of episodes is done."""


class Tape:
    """The recorded draws, one queue per role."""

    def __init__(self, path):
        self.queues = collections.defaultdict(collections.deque)
        with open(path) as f:
            for line in f:
                rec = json.loads(line)
                self.queues[rec["role"]].append(rec)
        self.taken = collections.Counter()

    def take(self, role, shape, where):
        q = self.queues[role]
        if not q:
            raise TapeMismatch(f"{where}: their loop asks for draw {self.taken[role]} of role '{role}' "
                               f"(shape {list(shape)}), the tape holds only {self.taken[role]}")
        rec = q.popleft()
        if list(rec["shape"]) != list(shape):
            raise TapeMismatch(f"{where}: their draw {self.taken[role]} of role '{role}' has shape {list(shape)}, "
                               f"the tape's has {rec['shape']} (recorded at episode {rec['episode']}, step {rec['step']}, "
                               f"update {rec['update']})")
        self.taken[role] += 1
        return rec["values"]

    def left(self):
        return {role: len(q) for role, q in self.queues.items() if q}


class Loop:
    """Where their loop is, and what the current step has done so far."""

    def __init__(self, episodes):
        self.episodes = episodes
        self.episode = -1
        self.step = 0
        self.updates = 0
        self.mode = None          # 'act' inside select_action*, 'update' inside update_parameters
        self.controller = None
        self.done = None
        self.memory_k = None
        self.node_mse = None
        self.constraint_loss = {}
        self.internals = {}       # per controller: the hinged expectations (and the CLF ratio) of the update
        self.memories = []        # ReplayMemory instances in creation order: [memory, NODE_memory]
        self.armed = False        # set once the agent exists: resets before that are their env's constructor's

    def where(self):
        return f"episode {self.episode}, step {self.step}, update {self.updates}"


def number(x):
    """A JSON-safe float of a tensor, numpy or Python scalar (inf/nan as names, as ours writes them)."""
    x = float(x.item() if hasattr(x, "item") else x)
    if x != x:
        return "nan"
    if x in (float("inf"), float("-inf")):
        return "inf" if x > 0 else "-inf"
    return x


def install_patches(ref_dir, run_dir, tape, loop, events):
    import numpy as np
    import torch
    from safetensors.numpy import load_file

    code_dir = os.path.join(ref_dir, REF_CODE)
    sys.path.insert(0, code_dir)
    import sac_cbf_clf.model as model
    import sac_cbf_clf.sac_cbf_clf as agent_mod
    import sac_cbf_clf.replay_memory as replay_memory
    import envs.simulated_cars_env as cars

    model.device = torch.device("cpu")
    init = load_file(os.path.join(run_dir, "init", "checkpoint.safetensors"))

    def emit(rec):
        events.write(json.dumps(rec) + "\n")

    # Initial weights: ours, loaded after their constructor has built (and seeded) everything.
    agent_init = agent_mod.SAC_CBF_CLF.__init__

    def patched_init(self, *args, **kwargs):
        agent_init(self, *args, **kwargs)
        for ours, attr in NETS.items():
            net = getattr(self, attr)
            state = {k[len(ours) + 1:]: torch.from_numpy(v.copy()) for k, v in init.items() if k.startswith(ours + ".")}
            missing = set(net.state_dict()) - set(state)
            if missing:
                raise TapeMismatch(f"initial weights: our checkpoint lacks {sorted(missing)} of their `{attr}`")
            net.load_state_dict(state, strict=True)
        loop.armed = True
        self.action_space.sample = lambda: np.array(tape.take("warmup_action", [self.action_space.shape[0]], loop.where()),
                                                     dtype=np.float32)

    agent_mod.SAC_CBF_CLF.__init__ = patched_init

    # Standard-normal draws of the reparameterised samples.
    def rsample(self, sample_shape=torch.Size()):
        shape = self._extended_shape(sample_shape)
        role = {"act": "acting_noise", "update": "update_noise"}.get(loop.mode)
        if role is None:
            raise TapeMismatch(f"{loop.where()}: a Normal.rsample() outside acting and updates")
        eps = torch.tensor(tape.take(role, list(shape), loop.where()), dtype=self.loc.dtype).reshape(shape)
        return self.loc + eps * self.scale

    torch.distributions.Normal.rsample = rsample

    def acting(name, controller):
        orig = getattr(agent_mod.SAC_CBF_CLF, name)

        def select(self, state, evaluate=False, warmup=False):
            loop.mode, loop.controller = "act", controller
            try:
                return orig(self, state, evaluate=evaluate, warmup=warmup)
            finally:
                loop.mode = None
        setattr(agent_mod.SAC_CBF_CLF, name, select)

    acting("select_action", "primary")
    acting("select_action_backup", "backup")

    # Batch indices.
    memory_init = replay_memory.ReplayMemory.__init__

    def patched_memory_init(self, capacity, seed):
        memory_init(self, capacity, seed)
        loop.memories.append(self)

    def patched_sample(self, batch_size):
        role = "replay_indices" if self is loop.memories[0] else "node_indices"
        idx = tape.take(role, [batch_size], loop.where())
        batch = [self.buffer[int(i)] for i in idx]
        return tuple(map(np.stack, zip(*batch)))

    memory_push = replay_memory.ReplayMemory.push

    def patched_push(self, state, action, reward, constraint, previous_positions, next_positions, next_state, mask,
                     t=None, next_t=None):
        memory_push(self, state, action, reward, constraint, previous_positions, next_positions, next_state, mask, t, next_t)
        k = round(t / 0.02)
        if self is loop.memories[0]:
            loop.memory_k = float(k)
            return
        # The NODE memory stores every step, after the primary memory: the step is complete.
        emit({"kind": "step", "episode": loop.episode, "step": loop.step, "update": loop.updates,
              "controller": loop.controller, "action": [float(a) for a in action], "obs": [float(o) for o in state],
              "next_obs": [float(o) for o in next_state], "reward": float(reward), "done": bool(loop.done),
              "mask": float(mask), "memory_k": loop.memory_k, "node_k": float(k)})
        loop.memory_k = None
        loop.step += 1

    replay_memory.ReplayMemory.__init__ = patched_memory_init
    replay_memory.ReplayMemory.sample = patched_sample
    replay_memory.ReplayMemory.push = patched_push

    # Resets: their draw, then the tape's state (which carries our draw).
    env_reset = cars.SimulatedCarsEnv.reset

    def patched_reset(self):
        if not loop.armed:
            return env_reset(self)
        loop.episode += 1
        loop.step = 0
        events.flush()
        if loop.episode >= loop.episodes:
            raise StopRun()
        env_reset(self)
        self.state = np.array(tape.take("reset_state", [len(self.state)], loop.where()), dtype=np.float64)
        return self._get_obs()

    env_step = cars.SimulatedCarsEnv.step

    def patched_step(self, action):
        out = env_step(self, action)
        loop.done = out[5]
        return out

    cars.SimulatedCarsEnv.reset = patched_reset
    cars.SimulatedCarsEnv.step = patched_step

    # Updates: the NODE loss, the constraint parts, then the returned losses and the scalars after it.
    node_train_step = agent_mod.train_step

    def patched_train_step(*args, **kwargs):
        loss = node_train_step(*args, **kwargs)
        # Their train_step returns the MSE divided by `horizon` (the NODE batch size): undo that.
        loop.node_mse = loss * kwargs["horizon"]
        return loss

    agent_mod.train_step = patched_train_step

    def capture(name, key):
        orig = getattr(agent_mod.SAC_CBF_CLF, name)

        def part(self, *args, **kwargs):
            out = orig(self, *args, **kwargs)
            loop.constraint_loss[key] = number(out)
            return out
        setattr(agent_mod.SAC_CBF_CLF, name, part)

    capture("get_cbf_clf_part", "primary")
    capture("backup_get_cbf_clf_part", "backup")

    # The constraint internals are locals of their loss functions: read them as each returns, through a
    # trace function that follows only those two frames (and only during updates).
    internal_frames = {agent_mod.SAC_CBF_CLF.get_policy_loss_2.__code__: ("primary", "required_matrix", "ratio"),
                       agent_mod.SAC_CBF_CLF.backup_get_policy_loss_2.__code__: ("backup", "backup_required_matrix", None)}

    def trace_calls(frame, event, _arg):
        spec = internal_frames.get(frame.f_code)
        if event != "call" or spec is None:
            return None

        def on_return(frame, event, _arg):
            if event == "return":
                side, matrix, ratio = spec
                values = frame.f_locals[matrix].detach().reshape(-1)
                loop.internals[side] = {"expectations": [number(v) for v in values],
                                        "clf_ratio": number(frame.f_locals[ratio]) if ratio else "nan"}
            return on_return
        return on_return

    update = agent_mod.SAC_CBF_CLF.update_parameters

    def patched_update(self, memory, batch_size, updates, *args, **kwargs):
        loop.mode, loop.node_mse, loop.constraint_loss, loop.internals = "update", None, {}, {}
        sys.settrace(trace_calls)
        try:
            qf1, qf2, lf, policy_loss_1, _alpha_loss, _alpha = update(self, memory, batch_size, updates, *args, **kwargs)
        finally:
            sys.settrace(None)
            loop.mode = None
        emit({"kind": "update", "episode": loop.episode, "step": loop.step, "update": updates,
              "node_mse": None if loop.node_mse is None else number(loop.node_mse),
              "qf1_loss": number(qf1), "qf2_loss": number(qf2), "lyapunov_loss": number(lf),
              "primary": {"sac_loss": number(policy_loss_1), "constraint_loss": loop.constraint_loss.get("primary"),
                          "multipliers": [number(v) for v in self.lambda_values], **loop.internals.get("primary", {})},
              "backup": {"constraint_loss": loop.constraint_loss.get("backup"),
                         "multipliers": [number(v) for v in self.backup_lambda_values], **loop.internals.get("backup", {})},
              "alpha": number(self.alpha), "backup_alpha": number(self.backup_alpha), "penalty": number(self.augmented_term)})
        loop.updates = updates + 1
        return qf1, qf2, lf, policy_loss_1, _alpha_loss, _alpha

    agent_mod.SAC_CBF_CLF.update_parameters = patched_update
    return code_dir


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: as many as ours ran)")
    args = p.parse_args()
    ref_dir = os.environ.get("REF_DIR")
    if not ref_dir or not os.path.isdir(os.path.join(ref_dir, REF_CODE)):
        sys.exit(f"run_theirs.py: set REF_DIR to the folder holding {REF_CODE} (see README.md)")
    run_dir = os.path.abspath(args.run_dir)
    with open(os.path.join(run_dir, "run.json")) as f:
        ours = json.load(f)
    episodes = args.episodes if args.episodes is not None else ours["episodes"]
    tape = Tape(os.path.join(run_dir, "tape.jsonl"))
    loop = Loop(episodes)
    work = os.path.join(run_dir, "theirs_work")
    os.makedirs(work, exist_ok=True)
    started = time.time()
    status = "complete"
    with open(os.path.join(run_dir, "theirs.jsonl"), "w") as events:
        code_dir = install_patches(ref_dir, run_dir, tape, loop, events)
        os.chdir(work)
        sys.argv = [os.path.join(code_dir, "main.py")] + FLAGS + ["--seed", str(ours["seed"])]
        try:
            runpy.run_path(sys.argv[0], run_name="__main__")
        except StopRun:
            pass
        except TapeMismatch as e:
            status = f"stopped: {e}"
            print(f"run_theirs.py: {e}", file=sys.stderr)
    info = {"status": status, "episodes_done": max(loop.episode, 0), "updates": loop.updates,
            "draws_taken": dict(tape.taken), "draws_left": tape.left(), "seconds": round(time.time() - started, 1),
            "flags": FLAGS + ["--seed", str(ours["seed"])]}
    with open(os.path.join(run_dir, "theirs_info.json"), "w") as f:
        json.dump(info, f, indent=1)
    print(json.dumps(info))


if __name__ == "__main__":
    main()
