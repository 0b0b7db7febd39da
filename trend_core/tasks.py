"""The task table: every Meta-World v3 task, one row each. Adding a task is adding a row here.

A row says everything the project needs about a task: its scripted expert (demonstrations), the
goal instruction annotators and the VLM read, the camera and crop its clips and VLM images are
rendered with, and the observation/action sizes the networks and the wire validation use.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

Crop = tuple[float, float, float, float]  # fractions (left, top, right, bottom) of the frame

# The default cameras see the table with a band of empty background above it; this keeps the arm
# and the table (square, so the VLM's images are not distorted).
_TABLE: Crop = (0.10, 0.15, 0.95, 1.0)
_FULL: Crop = (0.0, 0.0, 1.0, 1.0)
_NEAR_CROP: Crop = (0.05, 0.10, 0.95, 1.0)  # corner4: the arm's base on the right, background on top

# Meta-World's cameras as used here: "corner" looks at the table from the front left (the paper's
# Button-Press and Drawer-Open); "corner3" (_high) from high on the other side, the whole table and
# tall objects (doors, windows, the coffee machine) in view; "corner4" (_near) from nearer and lower,
# small objects (pucks, pegs, balls) and their goal markers large enough to see.


@dataclass(frozen=True)
class TaskSpec:
    name: str
    expert_policy: str  # class name in metaworld.policies
    instruction: str  # goal text shown to annotators and VLMs ("... to <goal>")
    camera: str = "corner"  # Meta-World camera used for clips, policy videos and VLM images
    crop: Crop = _TABLE  # VLM image crop (labeller.vlm.crops overrides it)
    num_demos: int = 1  # demos by default; the paper's three tasks: 1 / 2 / 3
    obs_dim: int = 39  # every v3 task: hand, gripper, 2 objects (7 each), previous frame, goal
    act_dim: int = 4  # end-effector xyz delta + gripper


def _t(name: str, policy: str, instruction: str, camera: str = "corner", crop: Crop = _TABLE,
       num_demos: int = 1) -> TaskSpec:
    return TaskSpec(name, f"Sawyer{policy}V3Policy", instruction, camera, crop, num_demos)


def _high(name: str, policy: str, instruction: str) -> TaskSpec:
    return _t(name, policy, instruction, "corner3", _FULL)


def _near(name: str, policy: str, instruction: str) -> TaskSpec:
    return _t(name, policy, instruction, "corner4", _NEAR_CROP)


# Cameras were chosen by looking at every task from each of Meta-World's cameras at the start of an
# episode and 60 expert steps in: the one where the object, its goal and the gripper stay in view.
_ROWS: tuple[TaskSpec, ...] = (
    _near("assembly-v3", "Assembly", "to pick up the ring by its handle and put it down over the peg"),
    _near("basketball-v3", "Basketball", "to pick up the ball and drop it through the basketball hoop"),
    _near("bin-picking-v3", "BinPicking", "to pick the puck up out of the red bin and put it into the blue bin"),
    _near("box-close-v3", "BoxClose", "to pick up the lid and put it on the box"),
    _t("button-press-topdown-v3", "ButtonPressTopdown", "to press the button down from above"),
    _t("button-press-topdown-wall-v3", "ButtonPressTopdownWall",
       "to press the button down from above, behind the small wall"),
    _t("button-press-v3", "ButtonPress", "to push the red button on the yellow box all the way in", num_demos=1),
    _t("button-press-wall-v3", "ButtonPressWall", "to push the button in, reaching past the wall in front of it"),
    _high("coffee-button-v3", "CoffeeButton", "to push the button on the front of the coffee machine"),
    _high("coffee-pull-v3", "CoffeePull", "to pull the mug out from under the coffee machine to the goal"),
    _high("coffee-push-v3", "CoffeePush", "to push the mug under the coffee machine's spout"),
    _near("dial-turn-v3", "DialTurn", "to turn the dial on the box"),
    _near("disassemble-v3", "Disassemble", "to lift the ring by its handle up and off the peg"),
    _high("door-close-v3", "DoorClose", "to swing the door shut"),
    _high("door-lock-v3", "DoorLock", "to turn the lock on the door downwards"),
    _high("door-open-v3", "DoorOpen", "to pull the door open by its handle"),
    _high("door-unlock-v3", "DoorUnlock", "to turn the lock on the door to unlock it"),
    _near("hand-insert-v3", "HandInsert", "to put the puck into the hole in the table"),
    _t("drawer-close-v3", "DrawerClose", "to push the drawer shut"),
    _t("drawer-open-v3", "DrawerOpen", "to open the drawer", num_demos=2),
    _near("faucet-open-v3", "FaucetOpen", "to turn the faucet's handle to open it"),
    _near("faucet-close-v3", "FaucetClose", "to turn the faucet's handle to close it"),
    _t("hammer-v3", "Hammer", "to pick up the hammer and drive the nail into the box with it", "corner3", _FULL,
       num_demos=3),
    _t("handle-press-side-v3", "HandlePressSide", "to press the handle down, from the side"),
    _t("handle-press-v3", "HandlePress", "to press the handle down"),
    _t("handle-pull-side-v3", "HandlePullSide", "to pull the handle up, from the side"),
    _t("handle-pull-v3", "HandlePull", "to pull the handle up"),
    _near("lever-pull-v3", "LeverPull", "to pull the lever up"),
    _near("pick-place-wall-v3", "PickPlaceWall", "to pick up the puck and place it at the goal behind the wall"),
    _near("pick-out-of-hole-v3", "PickOutOfHole", "to pick the puck up out of the hole in the table"),
    _near("pick-place-v3", "PickPlace", "to pick up the puck and place it at the goal in the air"),
    _high("plate-slide-v3", "PlateSlide", "to slide the plate forward into the goal in the cabinet"),
    _high("plate-slide-side-v3", "PlateSlideSide", "to slide the plate sideways into the goal in the cabinet"),
    _high("plate-slide-back-v3", "PlateSlideBack", "to slide the plate back out of the cabinet to the goal"),
    _high("plate-slide-back-side-v3", "PlateSlideBackSide", "to slide the plate sideways out of the cabinet"),
    _high("peg-insert-side-v3", "PegInsertionSide", "to pick up the peg and push it sideways into the hole in the box"),
    _near("peg-unplug-side-v3", "PegUnplugSide", "to pull the peg sideways out of the hole in the box"),
    _near("soccer-v3", "Soccer", "to push the ball into the goal"),
    _near("stick-push-v3", "StickPush", "to grasp the stick and push the thermos to the goal with it"),
    _near("stick-pull-v3", "StickPull", "to grasp the stick and pull the thermos to the goal with it"),
    _near("push-v3", "Push", "to push the puck to the goal"),
    _near("push-wall-v3", "PushWall", "to push the puck around the wall to the goal"),
    _near("push-back-v3", "PushBack", "to pull the puck back to the goal"),
    _near("reach-v3", "Reach", "to move the gripper to the goal position"),
    _near("reach-wall-v3", "ReachWall", "to move the gripper past the wall to the goal position"),
    _high("shelf-place-v3", "ShelfPlace", "to pick up the puck and put it on the shelf"),
    _near("sweep-into-v3", "SweepInto", "to sweep the puck into the hole in the table"),
    _near("sweep-v3", "Sweep", "to sweep the puck off the edge of the table"),
    _high("window-open-v3", "WindowOpen", "to slide the window open"),
    _high("window-close-v3", "WindowClose", "to slide the window shut"),
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in _ROWS}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)
# The paper's three tasks (its Figures 2-5), in its order: the GPU protocol's grid.
PAPER_TASKS: tuple[str, ...] = ("button-press-v3", "drawer-open-v3", "hammer-v3")
assert set(PAPER_TASKS) <= set(TASKS)


def unknown_task_message(task: object) -> str:
    near = difflib.get_close_matches(str(task), TASK_NAMES, n=3, cutoff=0.5)
    hint = f" (did you mean {' or '.join(near)}?)" if near else ""
    return (f"unknown task {task!r}{hint}; `trend tasks` lists the {len(TASKS)} Meta-World v3 tasks "
            f"(trend_core/tasks.py: {', '.join(TASK_NAMES[:2])}, ...)")


def task_spec(task: str) -> TaskSpec:
    try:
        return TASKS[task]
    except (KeyError, TypeError):
        raise ValueError(unknown_task_message(task)) from None
