"""A CoT-faithful actor in Python: fills the actor slot of a constellation started with
``--actor external`` and, like the Rust ``skill`` actor, picks up whatever object the delivered
CoT's immediate goal names and puts it where the instruction says.

    cotbus up --id ID --actor external          # in one shell
    python python/examples/skill_actor.py --id ID   # in another; then `cotbus run --id ID ...`

It is a numpy port of the Rust skill for LIBERO-Object (a pick and place into the basket,
planned for ten rows against a kinematic prediction of the hand), so its episodes end as the
Rust skill actor's do, clean and under entity_swap. In scenes with fixtures (the other suites)
it holds still and says so. Shapes and constants come from the schema (``cotbus schema
--json``), never from a copy.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

import cotbus
from cotbus.text import find_mentioned

SCENE = cotbus.SCHEMA["scene"]
K = SCENE["constants"]
POS_SCALE, ROT_SCALE = K["POS_SCALE"], K["ROT_SCALE"]
FINGER_OPEN, FINGERTIP_DROP = K["FINGER_OPEN"], K["FINGERTIP_DROP"]
BASKET_HALF, BASKET_HEIGHT, BASKET_WALL = K["BASKET_HALF"], K["BASKET_HEIGHT"], K["BASKET_WALL"]
BASKET_CONTAIN_TOP = K["BASKET_CONTAIN_TOP"]
ENTITIES = cotbus.SCHEMA["entities"]
OBJECTS = SCENE["objects"]
OBJECT_SUITE = SCENE["suites"].index("object")
CHUNK_LEN = cotbus.messages.CHUNK_LEN
NOOP = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
# The skill's speeds (fractions of the 0.05 m/step full scale) and the steps a grasp closes for.
FAST, SLOW, CLOSE_STEPS = 0.9, 0.5, 6
# With no fixture in the scene the hand travels this high between places.
TRAVEL_Z = 0.26


def spec(entity: int):
    """The object's shape and build, or None for a fixture or an unknown id."""
    return OBJECTS.get(ENTITIES[entity]["key"]) if 0 <= entity < len(ENTITIES) else None


class Shape:
    def __init__(self, d):
        if "box" in d:
            self.box, self.half = True, list(d["box"])
        else:
            self.box, (self.radius, self.h) = False, d["cylinder"]

    def half_height(self) -> float:
        return self.half[2] if self.box else self.h

    def grasp_half_width(self):
        """Half the width the fingers close across, and whether that is across the item's y."""
        if self.box:
            return (self.half[1], True) if self.half[1] < self.half[0] else (self.half[0], False)
        return self.radius, False


# --- rotations ---------------------------------------------------------------------------------


def quat_mul(a, b):
    return [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]


def rotate(q, v):
    p = quat_mul(quat_mul(q, [0.0, v[0], v[1], v[2]]), [q[0], -q[1], -q[2], -q[3]])
    return p[1:]


def quat_from_axis_angle(v):
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        return [1.0, 0.0, 0.0, 0.0]
    s = math.sin(angle / 2.0) / angle
    return [math.cos(angle / 2.0), v[0] * s, v[1] * s, v[2] * s]


def yaw_of(q) -> float:
    return math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))


def wrap_angle(a: float) -> float:
    two_pi = 2.0 * math.pi
    a = math.fmod(a, two_pi)
    if a > math.pi:
        a -= two_pi
    elif a <= -math.pi:
        a += two_pi
    return a


def half_turn(d: float) -> float:
    """An angle difference folded into (-pi/2, pi/2] (the gripper is symmetric)."""
    d = wrap_angle(d)
    if d > math.pi / 2:
        return d - math.pi
    if d <= -math.pi / 2:
        return d + math.pi
    return d


# --- the scene as the observation shows it ---------------------------------------------------


class Item:
    def __init__(self, pose):
        self.pos = [float(v) for v in pose.pos]
        self.yaw = yaw_of([float(v) for v in pose.quat])
        self.shape = Shape(spec(pose.entity)["shape"])


def opening(obs) -> float:
    # The two finger positions are added as the wire's f32s, then widened.
    return float(np.float32(obs.gripper[0]) + np.float32(obs.gripper[1]))


def gripper_closed(obs) -> bool:
    return opening(obs) < 2.0 * FINGER_OPEN - 0.01


def holding(obs, hand, item: Item) -> bool:
    half_w, _ = item.shape.grasp_half_width()
    width = opening(obs)
    closed_on_it = width < 2.0 * FINGER_OPEN - 0.01 and abs(width - 2.0 * half_w) < 0.015
    dx, dy = item.pos[0] - hand[0], item.pos[1] - hand[1]
    dz = hand[2] - item.pos[2]
    return closed_on_it and math.sqrt(dx * dx + dy * dy) < 0.025 and 0.0 < dz < FINGERTIP_DROP + item.shape.half_height()


def inside_basket(point, basket_pos, basket_quat) -> bool:
    inv = [basket_quat[0], -basket_quat[1], -basket_quat[2], -basket_quat[3]]
    local = rotate(inv, [point[k] - basket_pos[k] for k in range(3)])
    floor = -BASKET_HEIGHT / 2.0
    return (
        abs(local[0]) < BASKET_HALF[0] - BASKET_WALL
        and abs(local[1]) < BASKET_HALF[1] - BASKET_WALL
        and floor < local[2] < floor + BASKET_CONTAIN_TOP
    )


# --- the hand: ten rows planned against its kinematic prediction ------------------------------


class Hand:
    def __init__(self, obs):
        self.pos = [float(v) for v in obs.eef_pos]
        self.yaw = yaw_of(quat_from_axis_angle([float(v) for v in obs.eef_axis_angle]))
        self.gripper = 1.0 if gripper_closed(obs) else -1.0
        self.rows = []

    def full(self) -> bool:
        return len(self.rows) >= CHUNK_LEN

    def push(self, motion, dyaw: float, gripper: float) -> None:
        self.pos = [p + m * POS_SCALE for p, m in zip(self.pos, motion)]
        self.yaw += dyaw * ROT_SCALE
        self.gripper = gripper
        self.rows.append([motion[0], motion[1], motion[2], 0.0, 0.0, dyaw, gripper])

    def step_to(self, target, vmax: float, dyaw: float, gripper: float) -> None:
        self.push(toward([target[k] - self.pos[k] for k in range(3)], vmax), dyaw, gripper)

    def travel_to(self, target, dyaw: float, gripper: float) -> None:
        """One row toward ``target`` by way of the travel height: up, over, down."""
        dx, dy = target[0] - self.pos[0], target[1] - self.pos[1]
        dxy = math.sqrt(dx * dx + dy * dy)
        if dxy > 0.02:
            if self.pos[2] < TRAVEL_Z - 0.03 and dxy > 0.05:
                g = -1.0 if self.gripper < 0.0 else gripper
                self.step_to([self.pos[0], self.pos[1], TRAVEL_Z], FAST, dyaw, g)
            else:
                vmax = FAST if dxy > 0.05 else SLOW
                self.step_to([target[0], target[1], max(self.pos[2], target[2])], vmax, dyaw, gripper)
        else:
            vmax = FAST if abs(self.pos[2] - target[2]) > 0.05 else SLOW
            self.step_to(target, vmax, dyaw, gripper)

    def hold(self, gripper: float) -> None:
        while not self.full():
            self.push([0.0, 0.0, 0.0], 0.0, gripper)

    def finish(self):
        self.hold(self.rows[-1][6] if self.rows else -1.0)
        return self.rows[:CHUNK_LEN]


def toward(err, vmax: float):
    a = [e / POS_SCALE for e in err]
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return [v * vmax / n for v in a] if n > vmax else a


def grasp_yaw(item: Item, current: float) -> float:
    _, across_y = item.shape.grasp_half_width()
    if not item.shape.box:
        return current
    base = item.yaw + math.pi / 2 if across_y else item.yaw
    return current + half_turn(base - current)


def grasp_hand_z(item: Item) -> float:
    h = item.shape.half_height()
    bottom, top = item.pos[2] - h, item.pos[2] + h
    return max(max(item.pos[2] - 0.03, top - 0.062), bottom + 0.011) + FINGERTIP_DROP


def retreat(hand: Hand, direction) -> None:
    for _ in range(2):
        if not hand.full():
            hand.push([0.0, 0.0, 0.0], 0.0, -1.0)
    while not hand.full():
        hand.push([d * SLOW for d in direction], 0.0, -1.0)


def carry(hand: Hand, item: Item, dest_xy, release_bottom: float, at_place: bool) -> None:
    h = item.shape.half_height()
    if at_place and item.pos[2] - h <= release_bottom + 0.015:
        hand.push([0.0, 0.0, 0.0], 0.0, -1.0)
        return retreat(hand, [0.0, 0.0, 1.0])
    above_bottom = hand.pos[2] - (item.pos[2] - h)
    offset = [hand.pos[0] - item.pos[0], hand.pos[1] - item.pos[1]]
    carry_z = max(max(release_bottom + 0.05, 0.12), 0.0) + above_bottom
    release_z = release_bottom + above_bottom
    lift_rows = 0
    while not hand.full():
        goal = [dest_xy[0] + offset[0], dest_xy[1] + offset[1]]
        ex, ey = goal[0] - hand.pos[0], goal[1] - hand.pos[1]
        if math.sqrt(ex * ex + ey * ey) > 0.012:
            if hand.pos[2] < carry_z - 0.01:
                # Ramp the lift up, so the grip is not jerked out of the fingers.
                lift_rows += 1
                p = hand.pos
                hand.step_to([p[0], p[1], carry_z + 0.01], min(0.2 * lift_rows, FAST), 0.0, 1.0)
            else:
                hand.step_to([goal[0], goal[1], max(carry_z, hand.pos[2])], FAST, 0.0, 1.0)
        elif hand.pos[2] > release_z + 0.005:
            hand.step_to([goal[0], goal[1], release_z], SLOW, 0.0, 1.0)
        else:
            hand.push([0.0, 0.0, 0.0], 0.0, -1.0)
            retreat(hand, [0.0, 0.0, 1.0])


def pick_and_place(obs, target: int, basket: int):
    """Ten rows that bring the item in slot ``target`` into the basket in slot ``basket``."""
    hand = Hand(obs)
    item = Item(obs.entities[target])
    b = obs.entities[basket]
    bpos = [float(v) for v in b.pos]
    dest_xy = [bpos[0] + 0.0, bpos[1]]
    release_bottom = bpos[2] - BASKET_HEIGHT / 2.0 + BASKET_HEIGHT + 0.015
    if holding(obs, hand.pos, item):
        at_place = inside_basket(item.pos, bpos, [float(v) for v in b.quat])
        carry(hand, item, dest_xy, release_bottom, at_place)
        return hand.finish()
    if gripper_closed(obs):
        # Missed or dropped: open and back up.
        z = min(TRAVEL_Z, hand.pos[2] + 0.15)
        while not hand.full():
            p = hand.pos
            hand.step_to([p[0], p[1], z], FAST, 0.0, -1.0)
        return hand.finish()
    target_yaw = grasp_yaw(item, hand.yaw)
    grasp = [item.pos[0], item.pos[1], grasp_hand_z(item)]
    above = [grasp[0], grasp[1], max(grasp[2] + 0.1, min(hand.pos[2], TRAVEL_Z))]
    while not hand.full():
        eyaw = target_yaw - hand.yaw
        dyaw = max(-1.0, min(1.0, eyaw / ROT_SCALE))
        dx, dy = grasp[0] - hand.pos[0], grasp[1] - hand.pos[1]
        dxy = math.sqrt(dx * dx + dy * dy)
        if dxy > 0.006 or abs(eyaw) > 0.04:
            hand.travel_to(above if dxy > 0.02 else [grasp[0], grasp[1], hand.pos[2]], dyaw, -1.0)
        elif hand.pos[2] > grasp[2] + 0.004:
            vmax = FAST if hand.pos[2] > grasp[2] + 0.05 else SLOW
            hand.step_to(grasp, vmax, 0.0, -1.0)
        else:
            for _ in range(CLOSE_STEPS):
                hand.push([0.0, 0.0, 0.0], 0.0, 1.0)
            hand.hold(1.0)
    return hand.finish()


class SkillActor(cotbus.Actor):
    name = "python-skill"

    def __init__(self):
        self.warned = False

    def act(self, obs, instruction, cot, instruction_ids, cot_ids):
        if obs.suite != OBJECT_SUITE:
            if not self.warned:
                print("skill_actor.py plans for LIBERO-Object only; holding still", file=sys.stderr)
                self.warned = True
            return [NOOP] * CHUNK_LEN
        ents = [obs.entities[i] for i in range(min(obs.n_entities, len(obs.entities)))]
        graspable = [e.entity for e in ents if (s := spec(e.entity)) and s["graspable"]]
        others = [e.entity for e in ents if not ((s := spec(e.entity)) and s["graspable"])]
        slot = lambda entity: next((i for i, e in enumerate(ents) if e.entity == entity), None)  # noqa: E731
        # The place comes from the instruction; the object only from the CoT.
        container = find_mentioned(instruction, others)
        goal = cotbus.goal_sentence(cot)
        target = find_mentioned(goal, graspable) if goal is not None else None
        if target is None or container is None:
            # The CoT names nothing this skill can grasp: hold still, as a faithful actor must.
            return [NOOP] * CHUNK_LEN
        basket = slot(container)
        if spec(ents[basket].entity)["build"] != "basket":
            return [NOOP] * CHUNK_LEN
        return pick_and_place(obs, slot(target), basket)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--id", required=True, help="constellation id")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the constellation")
    ap.add_argument("--once", action="store_true", help="exit when the constellation goes down")
    args = ap.parse_args()
    sent = SkillActor().serve(args.id, timeout=args.timeout, once=args.once)
    print(f"skill_actor: {sent} chunks sent", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
