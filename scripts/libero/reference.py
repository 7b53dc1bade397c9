"""Runs LIBERO itself (robosuite 1.4.0, MuJoCo 3.3.7) as the reference the Rust world is held to.

For one task and fixture seed, and each init state asked, it does what LIBERO's evaluation loops
do: `env.seed`, `env.reset()`, `env.set_init_state(init_states[i])`, the settle steps of the no-op
action [0, 0, 0, 0, 0, 0, -1], then the policy steps. The actions come from a file (one JSON list of 7
numbers a line) or are drawn here (`--actions random:SEED`: uniform in [-1, 1] and rounded to
single precision, as actions cross the bus, the gripper's sign held for 5-20 steps so the fingers
open and close; the seed is offset by the init index; `--actions zero`). It writes one JSON object a
line on stdout: per init state a header, then per control step (settle steps included) the action,
qpos, qvel, the end-effector position and `check_success()`, then a footer with the wall time of
the steps alone.

`--ctrl` adds each substep's ctrl vector, so the same torques can be replayed open-loop on another
MuJoCo build. `--place-goal` moves the scene toward its goal before the first step (each goal
check's object above or into its target, each goal joint past its threshold), so that
`check_success` turns true and both sides' goal checks are compared where they matter; the header
then carries the state the episode starts from. No rendering is done.
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import export  # noqa: E402

SETTLE_STEPS = 10
NOOP = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]


def random_actions(seed, n):
    rng = np.random.default_rng(seed)
    out = []
    grip, left = -1.0, 0
    for _ in range(n):
        if left == 0:
            grip, left = -grip, int(rng.integers(5, 21))
        left -= 1
        a = rng.uniform(-1.0, 1.0, 6)
        out.append([float(np.float32(v)) for v in a] + [grip])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", required=True, choices=export.SUITES)
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--seed", type=int, default=42, help="fixture-sampler seed (env.seed)")
    ap.add_argument("--inits", default="0", help="init state indices: 0-49 or a list like 0,7")
    ap.add_argument("--actions", default="random:0", help="random:SEED, zero, or a file of JSON lists")
    ap.add_argument("--steps", type=int, default=100, help="policy steps after the settle steps")
    ap.add_argument("--ctrl", action="store_true", help="log every substep's ctrl")
    ap.add_argument("--place-goal", action="store_true", help="move the scene toward its goal first")
    args = ap.parse_args()

    name = export.task_map()[args.suite][args.task]
    root = export.libero_root
    bddl = os.path.join(root.get_libero_path("bddl_files"), args.suite, name + ".bddl")
    states = export.read_init_states(os.path.join(root.get_libero_path("init_states"), args.suite, name + ".pruned_init"))
    inits = export.parse_indices(args.inits)
    env = export.make_env(bddl)
    for init in inits:
        run_episode(env, args, states, init)
    env.close()


def episode_actions(args, init):
    if args.actions.startswith("random:"):
        return random_actions(int(args.actions.split(":", 1)[1]) + init, args.steps)
    if args.actions == "zero":
        return [[0.0] * 6 + [-1.0]] * args.steps
    with open(args.actions) as f:
        return [json.loads(line) for line in f if line.strip()][: args.steps]


# How far past its threshold a goal joint is set: slides in metres, hinges in radians.
JOINT_MARGIN = {"lt": -0.01, "gt": 0.004, "ge": 0.1}


def place_goal(env):
    """Moves each goal check's object to its target and each goal joint past its threshold."""
    import mujoco

    m, d = env.sim.model._model, env.sim.data._data

    def free_qpos(body_name):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body_name)
        j = m.body_jntadr[b]
        if j < 0 or m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            raise SystemExit(f"{body_name} has no free joint to move")
        return m.jnt_qposadr[j], m.jnt_dofadr[j]

    def put(body_name, pos):
        q, v = free_qpos(body_name)
        d.qpos[q:q + 3] = pos
        d.qvel[v:v + 6] = 0.0

    for c in export.goal_checks(env):
        kind = c["check"]
        if kind == "joints":
            joints = c["joints"] if c["quantifier"] == "all" else c["joints"][:1]
            for name in joints:
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
                d.qpos[m.jnt_qposadr[j]] = c["value"] + JOINT_MARGIN[c["cmp"]]
        elif kind == "in_site":
            put(c["body"], d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c["site"])])
        elif kind == "on_site":
            site = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c["site"])]
            put(c["body"], site + [0.0, 0.0, c["size"][2] + 0.03])
        elif kind == "on_object":
            base = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, c["base"])]
            put(c["top"], base + [0.0, 0.0, 0.08])
    mujoco.mj_forward(m, d)


def run_episode(env, args, states, init):
    actions = episode_actions(args, init)
    env.seed(args.seed)
    env.reset()
    env.set_init_state(states[init])
    sim = env.sim
    if args.place_goal:
        place_goal(env)
    eef = sim.model.site_name2id(env.env.robots[0].controller.eef_name)
    ctrl_log = []
    if args.ctrl:
        inner = sim.step

        def logged_step():
            ctrl_log.append([float(v) for v in sim.data.ctrl])
            inner()

        sim.step = logged_step
    header = {"suite": args.suite, "task": args.task, "seed": args.seed, "init": init,
              "settle_steps": SETTLE_STEPS, "nq": int(sim.model.nq), "nv": int(sim.model.nv)}
    if args.place_goal:
        header["start"] = {"time": float(sim.data.time), "qpos": [float(v) for v in sim.data.qpos],
                           "qvel": [float(v) for v in sim.data.qvel]}
    print(json.dumps(header))
    elapsed = 0.0
    plan = [NOOP] * SETTLE_STEPS + actions
    for step, action in enumerate(plan):
        ctrl_log.clear()
        t0 = time.perf_counter()
        env.step(np.array(action, dtype=np.float64))
        success = bool(env.check_success())
        elapsed += time.perf_counter() - t0
        eef_pos = [float(v) for v in sim.data.site_xpos[eef]]
        # The same check on the kinematics of the state logged (check_success above reads those
        # of the last substep's start); mj_forward leaves the dynamics as they are.
        sim.forward()
        success_on_state = bool(env.check_success())
        row = {"step": step, "action": [float(v) for v in action],
               "qpos": [float(v) for v in sim.data.qpos], "qvel": [float(v) for v in sim.data.qvel],
               "eef": eef_pos, "success": success,
               "success_on_state": success_on_state}
        if args.ctrl:
            row["ctrl"] = list(ctrl_log)
        print(json.dumps(row))
    print(json.dumps({"init": init, "steps": len(plan), "seconds": elapsed, "steps_per_second": len(plan) / elapsed}), flush=True)


if __name__ == "__main__":
    sys.exit(main())
