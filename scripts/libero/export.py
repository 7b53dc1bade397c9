"""Exports the real LIBERO benchmark for cotbus's `libero` world.

Run inside the venv that scripts/setup-libero.sh builds (robosuite 1.4.0, MuJoCo 3.3.7, hf_libero
0.1.6, the benchmark's assets). For each of the 40 tasks of libero_spatial, _object, _goal and _10
it writes, under OUT/<suite>/<index>/:

- task.json: the task's name, its language instruction, the BDDL goal resolved into the geometric
  checks LIBERO's `check_success` makes (bodies, geoms, sites with their sizes, joint thresholds),
  the robot's controller constants (OSC_POSE gains, limits, the nullspace posture, the gripper's
  speed), the 50 init states ([time, qpos, qvel] each) and the scene file of each seed;
- scene_seed<S>.xml: robosuite's input MJCF for that task with LIBERO's reset-time edits applied
  (its seeded placement sampler moves the jointless fixtures by writing `body_pos`/`body_quat` into
  the compiled model, and some `site_rgba` are set): every model field that differs from a fresh
  compile of `get_xml()` is written back into the XML with round-trip float precision, and any other
  difference stops the export.

`mj_saveLastXML` is not used: in MuJoCo 3.3.7 it drops `inertiagrouprange` (visual meshes would gain
mass) and keeps 6 digits. Assets stay where the packages installed them (absolute paths).

The init states are read from LIBERO's `.pruned_init` files (torch's zip format holding a numpy
array) with zipfile and pickle, so torch is not needed.
"""

import argparse
import importlib.util
import json
import os
import pickle
import sys
import xml.etree.ElementTree as ET
import zipfile

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import libero.libero as libero_root  # noqa: E402

SUITES = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
# Model fields LIBERO's reset edits, written back into the XML by element name.
EDITABLE = {"body_pos": ("body", "pos"), "body_quat": ("body", "quat"), "site_rgba": ("site", "rgba")}
# Derived at compile time from the meshes and used only to draw them; it differs between two
# compiles of the same XML in MuJoCo 3.3.7 and is not part of the scene.
IGNORED = {"mesh_polynormal"}

# How each articulated fixture class of LIBERO reads its joints (objects/articulated_objects.py):
# predicate -> (comparison, which end of the class's range is the threshold, quantifier over joints).
ARTICULATION = {
    "Microwave": {"open": ("lt", "open", max, "any"), "close": ("gt", "close", min, "all")},
    "WoodenCabinet": {"open": ("lt", "open", max, "any"), "close": ("gt", "close", min, "all")},
    "WhiteCabinet": {"open": ("lt", "open", max, "any"), "close": ("gt", "close", min, "all")},
    "ShortCabinet": {"open": ("gt", "open", min, "any"), "close": ("lt", "close", max, "all")},
    "ShortFridge": {"open": ("gt", "open", min, "any"), "close": ("lt", "close", max, "all")},
    "FlatStove": {"turnon": ("ge", "turnon", min, "any"), "turnoff": ("lt", "turnoff", max, "all")},
}


def fmt(values):
    """Space-separated floats that parse back to the same doubles."""
    return " ".join(repr(float(v)) for v in np.ravel(values))


def parse_indices(text):
    """`0-9` or `0,3,7` as a list of indices."""
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",") if v]


def task_map():
    path = os.path.join(os.path.dirname(libero_root.__file__), "benchmark", "libero_suite_task_map.py")
    # Loaded by path: the benchmark package's __init__ imports torch.
    spec = importlib.util.spec_from_file_location("libero_suite_task_map", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.libero_task_map


def instruction_from_name(name):
    """The instruction LIBERO's benchmark derives from a task's file name."""
    words = name
    if name[0].isupper():  # LIBERO-10 files start with their scene, e.g. LIVING_ROOM_SCENE2_put_...
        start = name.find("SCENE") + (8 if "SCENE10" in name else 7)
        words = name[start:]
    return " ".join(words.split("_"))


def read_init_states(path):
    with zipfile.ZipFile(path) as z:
        (pkl,) = [n for n in z.namelist() if n.endswith("/data.pkl")]
        states = pickle.loads(z.read(pkl))
    if not isinstance(states, np.ndarray) or states.dtype != np.float64 or states.ndim != 2:
        raise SystemExit(f"{path}: expected a 2-d float64 array of init states, found {type(states)}")
    return states


def make_env(bddl_path):
    from libero.libero.envs.env_wrapper import ControlEnv

    # No cameras and no renderer: the export and the reference runs need the physics only.
    return ControlEnv(bddl_file_name=bddl_path, use_camera_obs=False, has_offscreen_renderer=False)


def scene_xml(env):
    """robosuite's input XML with every reset-time edit of the compiled model written back."""
    xml = env.env.model.get_xml()
    live = env.sim.model._model
    fresh = mujoco.MjModel.from_xml_string(xml)
    root = ET.fromstring(xml)
    by_name = {}
    for kind in ("body", "site"):
        by_name[kind] = {e.get("name"): e for e in root.iter(kind) if e.get("name")}
    edits = 0
    for field in dir(live):
        if field.startswith("_") or field in IGNORED:
            continue
        a, b = getattr(live, field, None), getattr(fresh, field, None)
        if not isinstance(a, np.ndarray) or not isinstance(b, np.ndarray):
            continue
        if a.shape == b.shape and np.array_equal(a, b):
            continue
        if field not in EDITABLE or a.shape != b.shape:
            raise SystemExit(f"the reset changed model field {field}, which the export cannot write back")
        kind, attribute = EDITABLE[field]
        obj = mujoco.mjtObj.mjOBJ_BODY if kind == "body" else mujoco.mjtObj.mjOBJ_SITE
        for i in np.unique(np.nonzero(a != b)[0]):
            name = mujoco.mj_id2name(live, obj, int(i))
            if name not in by_name[kind]:
                raise SystemExit(f"{field}[{i}] changed but its {kind} has no name in the XML")
            by_name[kind][name].set(attribute, fmt(a[i]))
            edits += 1
    out = ET.tostring(root, encoding="unicode")
    check = mujoco.MjModel.from_xml_string(out)
    for field in EDITABLE:
        if not np.array_equal(getattr(check, field), getattr(live, field)):
            raise SystemExit(f"the written scene does not reproduce {field}")
    return out, edits


def geoms_of(obj):
    return sorted(obj.contact_geoms)


def entity(env, name):
    """What the goal checks need of one BDDL argument: a body, or a site of a fixture."""
    e = env.env
    if name in e.object_sites_dict:
        site = e.object_sites_dict[name]
        state = e.object_states_dict[name]
        parent = e.get_object(state.parent_name)
        return {
            "kind": "site",
            "site": name,
            "size": [float(v) for v in np.ravel(site.size)],
            "has_under": hasattr(site, "under"),
            "parent_class": type(parent).__name__ if parent is not None else None,
            "parent_geoms": geoms_of(parent) if parent is not None else None,
            "joints": list(site.joints or []),
        }
    obj = e.get_object(name)
    if obj is None:
        raise SystemExit(f"goal argument {name} is neither an object, a fixture nor a site")
    return {
        "kind": "body",
        "body": obj.root_body,
        "class": type(obj).__name__,
        "geoms": geoms_of(obj),
        "joints": list(obj.joints),
    }


def articulation(cls_name, obj, predicate):
    table = ARTICULATION.get(cls_name, {})
    if predicate not in table:
        raise SystemExit(f"no articulation rule for {predicate} on {cls_name}")
    cmp, key, pick, quantifier = table[predicate]
    ranges = obj.object_properties["articulation"][f"default_{key}_ranges"]
    return cmp, float(pick(ranges)), quantifier


def goal_checks(env):
    """The BDDL goal as the checks LIBERO's predicates make (envs/predicates, envs/object_states)."""
    e = env.env
    checks = []
    for atom in e.parsed_problem["goal_state"]:
        predicate = atom[0].lower()
        args = [entity(env, a) for a in atom[1:]]
        if predicate == "on":
            top, base = args
            if top["kind"] != "body":
                raise SystemExit(f"On with a site on top: {atom}")
            if base["kind"] == "body":
                checks.append({"check": "on_object", "top": top["body"], "top_geoms": top["geoms"],
                               "base": base["body"], "base_geoms": base["geoms"]})
            elif base["has_under"]:
                checks.append({"check": "on_site", "body": top["body"], "body_geoms": top["geoms"],
                               "site": base["site"], "size": base["size"], "parent_geoms": base["parent_geoms"]})
            else:
                checks.append({"check": "always"})
        elif predicate == "in":
            inner, outer = args
            if inner["kind"] != "body" or outer["kind"] != "site":
                raise SystemExit(f"In is exported for an object inside a site only: {atom}")
            checks.append({"check": "in_site", "body": inner["body"], "site": outer["site"], "size": outer["size"]})
        elif predicate in ("open", "close", "turnon", "turnoff"):
            (arg,) = args
            if arg["kind"] == "site":
                owner = e.get_object(e.object_states_dict[arg["site"]].parent_name)
                joints, cls_name = arg["joints"], arg["parent_class"]
            else:
                owner = e.get_object(atom[1])
                joints, cls_name = arg["joints"], arg["class"]
            cmp, value, quantifier = articulation(cls_name, owner, predicate)
            checks.append({"check": "joints", "predicate": predicate, "joints": joints, "cmp": cmp,
                           "value": value, "quantifier": quantifier})
        else:
            raise SystemExit(f"predicate {atom[0]} is not exported")
    return checks


def robot_constants(env):
    robot = env.env.robots[0]
    c = robot.controller
    m = env.sim.model
    low, high = robot.torque_limits
    return {
        "arm_joints": [m.joint_id2name(int(j)) for j in robot._ref_joint_indexes],
        "arm_actuators": [m.actuator_id2name(int(a)) for a in robot._ref_joint_actuator_indexes],
        "gripper_joints": list(robot.gripper_joints),
        "gripper_actuators": list(robot.gripper.actuators),
        "eef_site": c.eef_name,
        # The body whose orientation robosuite reports as robot0_eef_quat.
        "eef_body": robot.robot_model.eef_name,
        "kp": [float(v) for v in c.kp],
        "kd": [float(v) for v in c.kd],
        "input_max": [float(v) for v in c.input_max],
        "input_min": [float(v) for v in c.input_min],
        "output_max": [float(v) for v in c.output_max],
        "output_min": [float(v) for v in c.output_min],
        "nullspace_posture": [float(v) for v in c.initial_joint],
        "nullspace_kp": 10.0,
        "torque_low": [float(v) for v in low],
        "torque_high": [float(v) for v in high],
        "gripper_speed": float(robot.gripper.speed),
        "control_freq": float(env.env.control_freq),
        "model_timestep": float(m.opt.timestep),
        # Set when the controller is built at reset (the posture's end-effector orientation) and
        # kept by every action that does not rotate, the settle steps included.
        "initial_goal_ori": [float(v) for v in np.ravel(c.goal_ori)],
    }


def reset_controller_state(env):
    """What robosuite's OSC reads at the first substep of an episode.

    The controller is built at `env.reset()`, with the arm at its posture, and reads the robot's
    state then; `set_init_state` moves the arm without telling it, and its next read waits for its
    first torque computation to finish. So the first substep's goal and torques come from these
    values (only the gravity compensation is read live).
    """
    c = env.env.robots[0].controller
    if c.new_update:
        raise SystemExit("the controller would read the state afresh at the first substep; update the export")
    return {
        "ee_pos": [float(v) for v in c.ee_pos],
        "ee_ori": [float(v) for v in np.ravel(c.ee_ori_mat)],
        "ee_vel": [float(v) for v in c.ee_pos_vel],
        "ee_angvel": [float(v) for v in c.ee_ori_vel],
        "jac": [float(v) for v in np.ravel(c.J_full)],
        "mass": [float(v) for v in np.ravel(c.mass_matrix)],
        "q": [float(v) for v in c.joint_pos],
        "qdot": [float(v) for v in c.joint_vel],
    }


def export_task(suite, index, name, seeds, out_dir):
    bddl = os.path.join(libero_root.get_libero_path("bddl_files"), suite, name + ".bddl")
    init_path = os.path.join(libero_root.get_libero_path("init_states"), suite, name + ".pruned_init")
    states = read_init_states(init_path)
    os.makedirs(out_dir, exist_ok=True)
    env = make_env(bddl)
    scenes = {}
    info = None
    for seed in seeds:
        env.seed(seed)
        env.reset()
        xml, edits = scene_xml(env)
        file = f"scene_seed{seed}.xml"
        with open(os.path.join(out_dir, file), "w") as f:
            f.write(xml)
        scenes[str(seed)] = {"file": file, "edits": edits, "reset_controller_state": reset_controller_state(env)}
        if info is None:
            m = env.sim.model._model
            if states.shape[1] != 1 + m.nq + m.nv:
                raise SystemExit(f"{init_path}: init states have {states.shape[1]} values, the model needs {1 + m.nq + m.nv}")
            info = {
                "suite": suite,
                "index": index,
                "name": name,
                # What LIBERO's evaluation loops send the policy (benchmark.grab_language_from_filename).
                "instruction": instruction_from_name(name),
                "bddl_language": env.language_instruction,
                "bddl_file": os.path.relpath(bddl, libero_root.get_libero_path("bddl_files")),
                "goal": goal_checks(env),
                "robot": robot_constants(env),
                "cameras": {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"},
                "mujoco": mujoco.__version__,
                "nq": int(m.nq),
                "nv": int(m.nv),
                "init_states": [[float(v) for v in row] for row in states],
            }
    env.close()
    info["scenes"] = scenes
    with open(os.path.join(out_dir, "task.json"), "w") as f:
        json.dump(info, f)
    return info


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="export folder")
    ap.add_argument("--seeds", default="42,123,456", help="fixture-sampler seeds, one scene file each")
    ap.add_argument("--suites", default=",".join(SUITES))
    ap.add_argument("--tasks", default="0-9", help="task indices per suite: 0-9, or a list like 0,3")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    tasks = parse_indices(args.tasks)
    names = task_map()
    for suite in args.suites.split(","):
        for index in tasks:
            name = names[suite][index]
            out_dir = os.path.join(args.out, suite, str(index))
            info = export_task(suite, index, name, seeds, out_dir)
            print(f"exported {suite} {index}: {info['instruction']} ({len(info['goal'])} goal checks)", flush=True)


if __name__ == "__main__":
    sys.exit(main())
