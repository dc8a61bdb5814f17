"""Task difficulty as a measured output: when the sign is in view, when the turn starts.

The paper's task is hard because of the delay between the last sight of the sign and the
turn at the junction (its Figs. 4 and 5: sign last perceived at driving step 9, turn at 14,
"at least 5 timesteps"; 18 steps in env B). These functions measure that delay — and what
else decides how hard the world is — on any set of episodes, demonstrations or closed-loop
tests alike, so a world's difficulty is reported next to every success rate.

Step numbering: observation ``t`` of an episode is read at the pose reached after ``t``
steps; the first ``warmup`` of them are the stand-still warm-up. A *driving step* ``k`` is
observation ``warmup + k``: ``k = 0`` is the pose at which the robot starts to move, ``k``
the pose after ``k`` moves. Steps in the warm-up are negative (``-warmup .. -1``).
"""

from __future__ import annotations

import numpy as np

# |heading - 90 deg| [deg] within which the robot counts as driving straight up the corridor
TURN_HEADING_THRESHOLD_DEG = 10.0
# |heading - 90 deg| [deg] beyond which it has turned out of the corridor (into an arm)
TURNED_HEADING_DEG = 45.0


def cue_in_warmup(sees_sign: np.ndarray, warmup: int) -> np.ndarray:
    """Whether the sign is in view at any warm-up observation.

    Parameters
    ----------
    sees_sign : ndarray of bool, shape (E, T)
        Whether any sensor's nearest hit is the sign at each observation.
    warmup : int
        [steps] stand-still observations at the start.

    Returns
    -------
    ndarray of bool, shape (E,)
    """
    return np.asarray(sees_sign)[:, :warmup].any(axis=1)


#: How an episode received the cue: the split every success rate is reported under. ``warmup``:
#: the sign was in view at some stand-still observation; ``driving``: not then, but seen while
#: driving (the paper's task); ``never``: not seen at all.
CUE_GROUPS = ("warmup", "driving", "never")


def cue_group(sees_sign: np.ndarray, warmup: int) -> np.ndarray:
    """Index into :data:`CUE_GROUPS` of every episode: how it received the cue.

    Parameters
    ----------
    sees_sign : ndarray of bool, shape (E, T)
    warmup : int

    Returns
    -------
    ndarray of int, shape (E,)
        0 in view during the warm-up, 1 seen only while driving, 2 never seen.
    """
    sees_sign = np.asarray(sees_sign, dtype=bool)
    seen = sees_sign.any(axis=1)
    return np.where(cue_in_warmup(sees_sign, warmup), 0, np.where(seen, 1, 2))


def collided_before_goal(
    collisions: np.ndarray, warmup: int, steps_to_goal: np.ndarray
) -> np.ndarray:
    """Whether an episode collided on its way to the goal: at a driving step before the one
    that first reached it (the step that reaches it included), or at any step if it never did.

    Collisions after arrival (a controller never shown a stop drives into the arm's end
    wall) say nothing of how the robot got there, so they are counted apart.

    Parameters
    ----------
    collisions : ndarray of bool, shape (E, T)
        Whether step ``t`` ended in a collision (warm-up steps included: never).
    warmup : int
    steps_to_goal : ndarray, shape (E,)
        Driving steps until the goal was first reached (NaN: never).

    Returns
    -------
    ndarray of bool, shape (E,)
    """
    driving = np.asarray(collisions, dtype=bool)[:, warmup:]
    k = np.arange(driving.shape[1])
    limit = np.where(np.isfinite(steps_to_goal), steps_to_goal, np.inf)
    return (driving & (k[None, :] < limit[:, None])).any(axis=1)


def first_cue_step(sees_sign: np.ndarray, warmup: int) -> np.ndarray:
    """First *driving* step at which the sign is in view (NaN: never seen while driving).

    Parameters
    ----------
    sees_sign : ndarray of bool, shape (E, T)
    warmup : int

    Returns
    -------
    ndarray, shape (E,)  [driving steps, >= 0]
    """
    driving = np.asarray(sees_sign)[:, warmup:]
    return np.where(driving.any(axis=1), np.argmax(driving, axis=1), np.nan)


def last_cue_step(sees_sign: np.ndarray, warmup: int) -> np.ndarray:
    """Driving step at which the sign is seen for the last time (the paper's "last
    perception of the sign"); negative when it was last seen during the warm-up, NaN when
    never seen.

    Parameters
    ----------
    sees_sign : ndarray of bool, shape (E, T)
    warmup : int

    Returns
    -------
    ndarray, shape (E,)  [driving steps]
    """
    sees_sign = np.asarray(sees_sign)
    T = sees_sign.shape[1]
    last = T - 1 - np.argmax(sees_sign[:, ::-1], axis=1)
    return np.where(sees_sign.any(axis=1), last - warmup, np.nan)


def arm_entry_step(in_arm: np.ndarray) -> np.ndarray:
    """First driving step at which the robot is in an arm (NaN: never).

    Parameters
    ----------
    in_arm : ndarray of bool, shape (E, K)
        Whether the pose at driving steps ``0 .. K-1`` lies in either arm
        (:meth:`tmaze.sim.geometry.MazeGeometry.classify` is not ``NEITHER``).

    Returns
    -------
    ndarray, shape (E,)  [driving steps]
    """
    in_arm = np.asarray(in_arm, dtype=bool)
    return np.where(in_arm.any(axis=1), np.argmax(in_arm, axis=1), np.nan)


def turn_start_step(headings: np.ndarray, arm_entry: np.ndarray | None = None) -> np.ndarray:
    """Driving step at which the turn at the T-junction begins (the paper's Fig. 5: "the
    starting time of the turning at the T-junction").

    The last step whose heading is within :data:`TURN_HEADING_THRESHOLD_DEG` of straight up
    the corridor (90 deg) before the robot first enters an arm (``arm_entry``), so neither a
    robot knocked sideways by a collision in the corridor nor one turned back by the arm's
    end wall after arrival moves it. Without ``arm_entry``, before the heading first turns
    more than :data:`TURNED_HEADING_DEG` away from straight up. NaN for episodes that never
    enter an arm (or never turn that far), or were never straight before.

    Parameters
    ----------
    headings : ndarray, shape (E, K)
        Heading [deg] at driving steps ``0 .. K-1``.
    arm_entry : ndarray, shape (E,), optional
        :func:`arm_entry_step` of the same episodes.

    Returns
    -------
    ndarray, shape (E,)  [driving steps]
    """
    headings = np.asarray(headings, dtype=np.float64)
    off = np.abs((headings - 90.0 + 180.0) % 360.0 - 180.0)
    if arm_entry is None:
        turned = off > TURNED_HEADING_DEG
        end = np.where(turned.any(axis=1), np.argmax(turned, axis=1), -1)
    else:
        entry = np.asarray(arm_entry, dtype=np.float64)
        end = np.where(np.isfinite(entry), np.nan_to_num(entry, nan=-1.0), -1).astype(np.int64)
    n = off.shape[1]
    straight_before = (off <= TURN_HEADING_THRESHOLD_DEG) & (np.arange(n)[None, :] < end[:, None])
    last = n - 1 - np.argmax(straight_before[:, ::-1], axis=1)
    return np.where(straight_before.any(axis=1), last, np.nan)


def _mean_sd(values: np.ndarray) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    mean = float(v.mean()) if v.size else float("nan")
    sd = float(v.std(ddof=1)) if v.size > 1 else float("nan")
    return mean, sd


#: Keys of :func:`difficulty_stats`, in the order tables show them.
DIFFICULTY_KEYS = (
    "cue_warmup_rate",
    "cue_drive_rate",
    "cue_first_mean",
    "cue_last_mean",
    "cue_steps_mean",
    "turn_start_mean",
    "gap_mean",
    "gap_sd",
    "gap_n",
    "path_steps_mean",
    "path_steps_sd",
    "collision_rate",
    "collisions_mean",
    "collision_before_goal_rate",
    "goal_reached_rate",
    "goal_left_rate",
    "goal_arm_left_rate",
    *(f"{kind}_cue_{group}" for group in CUE_GROUPS for kind in ("n", "success")),
)


def difficulty_stats(
    sees_sign: np.ndarray,
    headings: np.ndarray,
    warmup: int,
    collisions: np.ndarray,
    path_steps: np.ndarray,
    gap_mask: np.ndarray | None = None,
    success: np.ndarray | None = None,
    ends_at_goal: np.ndarray | None = None,
    arm_entry: np.ndarray | None = None,
) -> dict[str, float]:
    """How hard a set of episodes was: cue visibility, cue-to-turn gap, path, collisions,
    and the success rate split by how the cue was received.

    Parameters
    ----------
    sees_sign : ndarray of bool, shape (E, T)
        Sign in view at each observation (warm-up included).
    headings : ndarray, shape (E, K)
        Heading [deg] at driving steps ``0 .. K-1`` (K = horizon + 1 with the final pose).
    warmup : int
        [steps] stand-still observations.
    collisions : ndarray of bool, shape (E, T)
        Whether each step ended in a collision.
    path_steps : ndarray, shape (E,)
        Driving steps until the episode's goal was first reached (NaN: never).
    gap_mask : ndarray of bool, shape (E,), optional
        Episodes the gap is averaged over (e.g. the successful runs, as the paper's
        examples are); default all.
    success : ndarray of bool, shape (E,), optional
        Whether each episode ended in its signalled arm; gives the split success rates and
        ``goal_arm_left_rate`` (NaN without it).
    ends_at_goal : ndarray of bool, shape (E,), optional
        Whether each episode's final position is at its goal; gives ``goal_left_rate``
        (NaN without it).
    arm_entry : ndarray, shape (E,), optional
        :func:`arm_entry_step` of each episode: the turn start is taken before it
        (:func:`turn_start_step`).

    Returns
    -------
    dict of str to float
        ``cue_warmup_rate`` — fraction of episodes with the sign in view during the warm-up;
        ``cue_drive_rate`` — fraction in which it is seen while driving;
        ``cue_first_mean`` — mean first driving step it is in view (episodes that see it
        while driving); ``cue_last_mean`` — mean step it is last seen (negative: in the
        warm-up); ``cue_steps_mean`` — mean number of driving steps with it in view;
        ``turn_start_mean`` [steps]; ``gap_mean``, ``gap_sd``, ``gap_n`` — turn start minus
        last sight of the sign over ``gap_mask`` episodes that turned and saw it;
        ``path_steps_mean``, ``path_steps_sd`` — driving steps to the goal (episodes that
        reach it); ``collision_rate`` — fraction of episodes with at least one collision;
        ``collisions_mean`` — collisions per episode; ``collision_before_goal_rate`` —
        fraction that collided on the way to the goal (:func:`collided_before_goal`);
        ``goal_reached_rate`` — fraction that reached their goal; ``goal_left_rate`` —
        fraction that reached it and did not end there; ``goal_arm_left_rate`` — fraction
        that reached it and did not end in its arm (a failure after arrival);
        ``n_cue_<group>``, ``success_cue_<group>`` for each of :data:`CUE_GROUPS` — how many
        episodes received the cue that way and the fraction of them that succeeded. Means of
        empty sets are NaN.
    """
    sees_sign = np.asarray(sees_sign, dtype=bool)
    mask = np.ones(sees_sign.shape[0], bool) if gap_mask is None else np.asarray(gap_mask, bool)
    last = last_cue_step(sees_sign, warmup)
    turn = turn_start_step(headings, arm_entry)
    gap = (turn - last)[mask]
    out = {
        "cue_warmup_rate": float(cue_in_warmup(sees_sign, warmup).mean()),
        "cue_drive_rate": float(sees_sign[:, warmup:].any(axis=1).mean()),
        "cue_first_mean": _mean_sd(first_cue_step(sees_sign, warmup))[0],
        "cue_last_mean": _mean_sd(last)[0],
        "cue_steps_mean": float(sees_sign[:, warmup:].sum(axis=1).mean()),
        "turn_start_mean": _mean_sd(turn)[0],
    }
    out["gap_mean"], out["gap_sd"] = _mean_sd(gap)
    out["gap_n"] = float(np.isfinite(gap).sum())
    out["path_steps_mean"], out["path_steps_sd"] = _mean_sd(path_steps)
    collisions = np.asarray(collisions, dtype=bool)
    out["collision_rate"] = float(collisions.any(axis=1).mean())
    out["collisions_mean"] = float(collisions.sum(axis=1).mean())
    path_steps = np.asarray(path_steps, dtype=np.float64)
    reached = np.isfinite(path_steps)
    out["collision_before_goal_rate"] = float(
        collided_before_goal(collisions, warmup, path_steps).mean()
    )
    out["goal_reached_rate"] = float(reached.mean())
    nan = float("nan")
    out["goal_left_rate"] = (
        nan if ends_at_goal is None else float((reached & ~np.asarray(ends_at_goal, bool)).mean())
    )
    out["goal_arm_left_rate"] = (
        nan if success is None else float((reached & ~np.asarray(success, bool)).mean())
    )
    group = cue_group(sees_sign, warmup)
    for g, name in enumerate(CUE_GROUPS):
        members = group == g
        out[f"n_cue_{name}"] = float(members.sum())
        out[f"success_cue_{name}"] = (
            float(np.asarray(success, bool)[members].mean())
            if success is not None and members.any()
            else nan
        )
    return out
