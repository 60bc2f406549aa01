"""Batched multi-agent environments of the CODA paper.

    env = envs.make("hc-k1", num_envs=8, seed=0)
    obs, state = env.reset()                    # (E, N, obs_dim), (E, state_dim), float32
    obs, state, reward, terminated, truncated, info = env.step(actions)  # actions (E, N, act_dim) in [-1, 1]

Task names (the paper's section 4.1):
    <robot>          fully observable: every agent sees the whole state (hop, ant, hc, sw)
    <robot>-k<K>     partially observable: every agent sees its K-hop joint neighbourhood (hc-k0, hc-k1, sw-k0, ...)
    pp-<radius>      continuous predator-prey, entities beyond the view radius are hidden (pp-0.5)

MaMuJoCo tasks are the Gymnasium v5 single-agent environments plus two index maps: the state entries
each agent observes (zero-padded to the largest agent) and the actuators each agent drives. The state
is the v5 observation. Every agent receives the team reward.

Episode ends: E environments step together and reset themselves. When environment e ends at a step
(`terminated[e] or truncated[e]`), the returned obs[e] and state[e] already belong to the next episode;
the last observation of the finished episode is in info["final_obs"][e] and info["final_state"][e]
(where no episode ended these equal the returned arrays). info["episode_return"] and
info["episode_length"] hold the running return and length of each environment's episode up to and
including this step, so where an episode ended they are that episode's return and length.
Truncation (the time limit) is not termination; both can be true at the final step, as in Gymnasium.
"""

import contextlib
import os
import re
import sys
import tempfile
from dataclasses import dataclass

import numpy as np

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display (docs/envs.md)


@dataclass(frozen=True)
class Joint:
    qpos: int  # index of the joint's position in the state
    qvel: int  # index of the joint's velocity in the state
    actuator: int  # index of the actuator that drives it
    bodies: tuple[int, ...] = ()  # Ant only: bodies whose contact forces (cfrc_ext) the joint reports


@dataclass(frozen=True)
class Robot:
    gym_id: str
    joints: dict[str, Joint]
    edges: tuple[tuple[str, ...], ...]  # (hyper)edges of the joint graph
    agents: tuple[tuple[str, ...], ...]  # joints of each agent, in agent order
    cfrc_start: int | None = None  # Ant: state index where the cfrc_ext block of body 1 begins


def _chain(names):
    return tuple(zip(names[:-1], names[1:]))


HALFCHEETAH_JOINTS = ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
HOPPER_JOINTS = ("thigh_joint", "leg_joint", "foot_joint")
SWIMMER_SEGMENTS = 10
SWIMMER_JOINTS = tuple(f"rot{k}" for k in range(SWIMMER_SEGMENTS))
ANT_BODIES = {"hip1": (1, 2), "ankle1": (2, 3, 4), "hip2": (1, 5), "ankle2": (5, 6, 7),
              "hip3": (1, 8), "ankle3": (8, 9, 10), "hip4": (1, 11), "ankle4": (11, 12, 13)}
ANT_JOINTS = ("hip1", "ankle1", "hip2", "ankle2", "hip3", "ankle3", "hip4", "ankle4")

ROBOTS = {
    # HalfCheetah-v5 state: qpos[1:] (8) then qvel (9); joint j has qpos 2+j, qvel 11+j; agent i drives actuator i.
    "hc": Robot(
        gym_id="HalfCheetah-v5",
        joints={name: Joint(2 + j, 11 + j, j) for j, name in enumerate(HALFCHEETAH_JOINTS)},
        edges=_chain(("bfoot", "bshin", "bthigh", "fthigh", "fshin", "ffoot")),
        agents=tuple((name,) for name in HALFCHEETAH_JOINTS),
    ),
    # Hopper-v5 state: qpos[1:] (5) then qvel (6); joint j has qpos 2+j, qvel 8+j.
    "hop": Robot(
        gym_id="Hopper-v5",
        joints={name: Joint(2 + j, 8 + j, j) for j, name in enumerate(HOPPER_JOINTS)},
        edges=_chain(HOPPER_JOINTS),
        agents=tuple((name,) for name in HOPPER_JOINTS),
    ),
    # Ant-v5 state: qpos[2:] (13), qvel (14), clipped cfrc_ext of bodies 1..13 (78). Actuators are ordered
    # hip4, ankle4, hip1, ankle1, hip2, ankle2, hip3, ankle3, so joint j (hip1 = 0) has actuator (j + 2) % 8.
    "ant": Robot(
        gym_id="Ant-v5",
        joints={name: Joint(5 + j, 19 + j, (j + 2) % 8, ANT_BODIES[name]) for j, name in enumerate(ANT_JOINTS)},
        edges=(("hip1", "ankle1"), ("hip2", "ankle2"), ("hip3", "ankle3"), ("hip4", "ankle4"),
               ("hip1", "hip2", "hip3", "hip4")),
        agents=(("hip1", "ankle1", "hip2", "ankle2"), ("hip3", "ankle3", "hip4", "ankle4")),
        cfrc_start=27,
    ),
    # 10-segment swimmer, state qpos[2:] (11: torso hinge, rot0..rot9) then qvel (13); agent j drives rot2j, rot2j+1.
    "sw": Robot(
        gym_id="Swimmer-v5",
        joints={name: Joint(1 + k, 14 + k, k) for k, name in enumerate(SWIMMER_JOINTS)},
        edges=_chain(SWIMMER_JOINTS),
        agents=tuple(SWIMMER_JOINTS[2 * j: 2 * j + 2] for j in range(SWIMMER_SEGMENTS // 2)),
    ),
}

TASK_PATTERNS = "<robot> (fully observable), <robot>-k<K> (K-hop local views), pp-<radius> (predator-prey)"
PAPER_TASKS = ("hop", "ant", "hc", "hc-k0", "hc-k1", "sw-k0", "pp-0.5")


def local_state_indices(robot: Robot, agent: tuple[str, ...], k: int) -> list[int]:
    """State indices agent `agent` observes with a K-hop view, in MaMuJoCo's order.

    Level 0 is the agent's own joints (qpos, qvel, and Ant's cfrc_ext); every further hop adds the
    breadth-first neighbours' qpos. Within a level joints are sorted by name; a joint appears once.
    """
    levels, seen = [sorted(agent)], set(agent)
    for _ in range(k):
        frontier = set(levels[-1])
        neighbours = {j for edge in robot.edges if frontier & set(edge) for j in edge} - seen
        levels.append(sorted(neighbours))
        seen |= neighbours
    indices, bodies_seen = [], set()
    for name in levels[0]:
        joint = robot.joints[name]
        indices += [joint.qpos, joint.qvel]
        for body in joint.bodies:  # Ant: 6 contact-force values per body, each body once per agent
            if body not in bodies_seen:
                bodies_seen.add(body)
                start = robot.cfrc_start + 6 * (body - 1)
                indices += list(range(start, start + 6))
    for level in levels[1:]:
        indices += [robot.joints[name].qpos for name in level]
    return indices


def swimmer_xml(segments: int = SWIMMER_SEGMENTS) -> str:
    """MJCF of an n-segment swimmer with the physics of Gymnasium's 3-link Swimmer-v5."""
    body, close = "", ""
    for k in range(segments):
        pos = "0.5 0 0" if k == 0 else "-1 0 0"
        # hinge axes alternate in sign along the body, rot0 and the last one +z: MaMuJoCo's ManySegmentSwimmer
        axis = 1 if k in (0, segments - 1) or k % 2 == 1 else -1
        body += (f'<body name="segment{k}" pos="{pos}">'
                 f'<geom density="1000" fromto="0 0 0 -1 0 0" size="0.1" type="capsule"/>'
                 f'<joint axis="0 0 {axis}" limited="true" name="rot{k}" pos="0 0 0" range="-100 100" type="hinge"/>')
        close += "</body>"
    motors = "".join(f'<motor ctrllimited="true" ctrlrange="-1 1" gear="150.0" joint="rot{k}"/>'
                     for k in range(segments))
    return f"""<mujoco model="swimmer{segments}">
  <compiler angle="degree" coordinate="local" inertiafromgeom="true"/>
  <option density="4000" integrator="RK4" timestep="0.01" viscosity="0.1"/>
  <default><geom conaffinity="0" condim="1" contype="0" rgba="0.8 0.6 .4 1"/><joint armature="0.1"/></default>
  <worldbody>
    <geom condim="3" name="floor" pos="0 0 -0.1" rgba="0.8 0.9 0.8 1" size="40 40 0.1" type="plane"/>
    <body name="torso" pos="0 0 0">
      <camera name="track" mode="trackcom" pos="0 -8 8" xyaxes="1 0 0 0 1 1"/>  <!-- far: 10 segments -->
      <geom density="1000" fromto="1.5 0 0 0.5 0 0" size="0.1" type="capsule"/>
      <joint axis="1 0 0" name="slider1" pos="0 0 0" type="slide"/>
      <joint axis="0 1 0" name="slider2" pos="0 0 0" type="slide"/>
      <joint axis="0 0 1" name="free_body_rot" pos="0 0 0" type="hinge"/>
      {body}{close}
    </body>
  </worldbody>
  <actuator>{motors}</actuator>
</mujoco>"""


@contextlib.contextmanager
def _without_settotalmass_warning():
    """MuJoCo 4 warns that `settotalmass` is deprecated for every Gymnasium model that sets it (the physics is
    unchanged): it writes the warning to the C-level stderr and appends it to MUJOCO_LOG.TXT in the current
    folder. While a model compiles, capture stderr and pass on everything else, and work in a temporary
    folder so that no log file is left behind."""
    sys.stderr.flush()
    saved, folder = os.dup(2), os.getcwd()
    with tempfile.TemporaryFile() as captured, tempfile.TemporaryDirectory() as scratch:
        os.dup2(captured.fileno(), 2)
        os.chdir(scratch)
        try:
            yield
        finally:
            os.chdir(folder)
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            text = captured.read().decode(errors="replace")
    kept = [line for line in text.splitlines() if line.strip() and "settotalmass" not in line]
    if kept:
        print("\n".join(kept), file=sys.stderr)


def _check_actions(actions, shape) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape != shape:
        raise ValueError(f"actions must have shape (num_envs, n_agents, act_dim) = {shape}, got {actions.shape}")
    if not np.isfinite(actions).all():
        raise ValueError(f"actions of shape {shape} contain NaN or inf")
    return np.clip(actions, -1.0, 1.0)


class MaMuJoCo:
    """E copies of a Gymnasium v5 MuJoCo robot, split into agents by a joint partition."""

    episode_limit = 1000

    def __init__(self, robot: Robot, k: int | None, num_envs: int, seed: int | np.random.SeedSequence,
                 render: bool = False):
        import gymnasium as gym  # imported here so predator-prey needs no MuJoCo

        kwargs = {}
        with _without_settotalmass_warning():
            if robot.gym_id == "Swimmer-v5":
                with tempfile.TemporaryDirectory() as folder:
                    kwargs["xml_file"] = os.path.join(folder, "swimmer10.xml")
                    with open(kwargs["xml_file"], "w") as f:
                        f.write(swimmer_xml())
                    self.envs = [gym.make(robot.gym_id, **kwargs, **(RENDER if render and e == 0 else {})).unwrapped
                                 for e in range(num_envs)]
            else:
                self.envs = [gym.make(robot.gym_id, **(RENDER if render and e == 0 else {})).unwrapped
                             for e in range(num_envs)]
        self.fps = round(1 / self.envs[0].dt)
        self.num_envs, self.n_agents = num_envs, len(robot.agents)
        self.state_dim = self.envs[0].observation_space.shape[0]
        # (N, obs_dim) state indices per agent; index state_dim points at an appended zero (padding).
        if k is None:
            views = [list(range(self.state_dim))] * self.n_agents
        else:
            views = [local_state_indices(robot, agent, k) for agent in robot.agents]
        self.obs_dim = max(len(view) for view in views)
        self.obs_index = np.array([view + [self.state_dim] * (self.obs_dim - len(view)) for view in views])
        # (N, act_dim) actuator indices per agent
        self.action_index = np.array([[robot.joints[name].actuator for name in agent] for agent in robot.agents])
        self.act_dim = self.action_index.shape[1]
        sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        self.seeds = [int(s) for s in sequence.generate_state(num_envs)]
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)

    def observe(self, state: np.ndarray) -> np.ndarray:
        """Local observations (..., N, obs_dim) from states (..., state_dim), for any leading shape."""
        state = np.asarray(state)
        padded = np.concatenate([state, np.zeros(state.shape[:-1] + (1,), state.dtype)], axis=-1)
        return padded[..., self.obs_index]

    def _reset_one(self, e: int, seed: int | None = None) -> np.ndarray:
        self.returns[e], self.lengths[e] = 0.0, 0
        state, _ = self.envs[e].reset(seed=seed)
        return state

    def reset(self):
        states = np.stack([self._reset_one(e, seed) for e, seed in enumerate(self.seeds)]).astype(np.float32)
        return self.observe(states), states

    def step(self, actions):
        actions = _check_actions(actions, (self.num_envs, self.n_agents, self.act_dim))
        joint_actions = np.zeros((self.num_envs, self.action_index.size))
        joint_actions[:, self.action_index.ravel()] = actions.reshape(self.num_envs, -1)
        states = np.empty((self.num_envs, self.state_dim), np.float32)
        rewards = np.empty(self.num_envs, np.float32)
        terminated = np.zeros(self.num_envs, bool)
        for e, env in enumerate(self.envs):
            states[e], rewards[e], terminated[e], _, _ = env.step(joint_actions[e])
        self.returns += rewards
        self.lengths += 1
        truncated = self.lengths >= self.episode_limit
        info = {"final_obs": self.observe(states), "final_state": states.copy(),
                "episode_return": self.returns.copy(), "episode_length": self.lengths.copy()}
        for e in np.flatnonzero(terminated | truncated):
            states[e] = self._reset_one(e)
        return self.observe(states), states, rewards, terminated, truncated, info

    def render(self) -> np.ndarray:
        """An RGB frame (H, W, 3) of environment 0 (made with render=True), from MuJoCo's offscreen renderer."""
        return self.envs[0].render()

    def close(self):
        for env in self.envs:
            env.close()


class PredatorPrey:
    """Continuous predator-prey (FACMAC's continuous_pred_prey_3a), vectorised over E worlds in numpy.

    Entities per world, in this order: 3 predators (the agents), 1 scripted prey, 2 landmarks.
    """

    episode_limit, fps = 50, 10
    n_agents, act_dim, obs_dim, state_dim = 3, 2, 16, 48
    dt, damping, contact_force, contact_margin = 0.1, 0.25, 100.0, 1e-3
    size = np.array([0.075] * 3 + [0.05] + [0.2] * 2)
    max_speed = np.array([1.0] * 3 + [1.3])  # movable entities only
    predator_accel, capture_reward, prey_samples = 3.0, 10.0, 100

    def __init__(self, view_radius: float, num_envs: int, seed: int | np.random.SeedSequence):
        self.view_radius, self.num_envs = view_radius, num_envs
        self.rng = np.random.default_rng(seed)
        self.pos = np.zeros((num_envs, 6, 2))
        self.vel = np.zeros((num_envs, 4, 2))
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)

    def _reset_worlds(self, envs: np.ndarray):
        n = len(envs)
        self.pos[envs, :4] = self.rng.uniform(-1, 1, (n, 4, 2))
        self.pos[envs, 4:] = self.rng.uniform(-0.9, 0.9, (n, 2, 2))
        self.vel[envs] = 0.0
        self.returns[envs], self.lengths[envs] = 0.0, 0

    def _state(self) -> np.ndarray:
        """(E, 48): the three predators' observations concatenated, as FACMAC's get_state."""
        pred = self.pos[:, :3]  # (E, 3, 2)
        rel_landmarks = self.pos[:, None, 4:] - pred[:, :, None]  # (E, 3, 2, 2)
        other_ids = np.array([[1, 2], [0, 2], [0, 1]])
        rel_others = pred[:, other_ids] - pred[:, :, None]  # (E, 3, 2, 2) other predators
        rel_prey = self.pos[:, None, 3:4] - pred[:, :, None]  # (E, 3, 1, 2)
        rel = np.concatenate([rel_landmarks, rel_others, rel_prey], axis=2)  # (E, 3, 5, 2)
        visible = np.linalg.norm(rel, axis=-1, keepdims=True) <= self.view_radius
        rel = rel * visible
        prey_vel = self.vel[:, None, 3] * visible[:, :, 4]  # (E, 3, 2), hidden with the prey
        obs = np.concatenate([self.vel[:, :3], pred, rel.reshape(-1, 3, 10), prey_vel], axis=-1)
        return obs.reshape(self.num_envs, self.state_dim).astype(np.float32)

    def observe(self, state: np.ndarray) -> np.ndarray:
        """Local observations (..., 3, 16) from states (..., 48): the state is the observations side by side."""
        state = np.asarray(state)
        return state.reshape(state.shape[:-1] + (self.n_agents, self.obs_dim))

    def reset(self):
        self._reset_worlds(np.arange(self.num_envs))
        state = self._state()
        return self.observe(state), state

    def _prey_force(self) -> np.ndarray:
        """Scripted prey: go to the sampled point of the unit disk farthest from the predator nearest the prey."""
        prey = self.pos[:, 3]  # (E, 2)
        radius = np.sqrt(self.rng.uniform(0, 1, (self.num_envs, self.prey_samples)))
        angle = self.rng.uniform(0, 2 * np.pi, (self.num_envs, self.prey_samples))
        offsets = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=-1)  # (E, S, 2)
        points = prey[:, None] + offsets
        dist = np.linalg.norm(points[:, None] - self.pos[:, :3, None], axis=-1)  # (E, 3, S)
        nearest = np.argmin(np.linalg.norm(self.pos[:, :3] - prey[:, None], axis=-1), axis=1)  # (E,)
        score = dist[np.arange(self.num_envs), nearest]  # (E, S)
        score[(dist < self.size[0] + self.size[3]).any(axis=1)] = -np.inf  # points touching a predator
        best = np.argmax(score, axis=1)
        force = offsets[np.arange(self.num_envs), best]
        force[score[np.arange(self.num_envs), best] < 0] = 0.0  # nowhere safe to go: stay
        return force

    def step(self, actions):
        actions = _check_actions(actions, (self.num_envs, self.n_agents, self.act_dim))
        force = np.zeros((self.num_envs, 6, 2))
        force[:, 3] = self._prey_force()
        force[:, :3] = self.predator_accel * actions
        # soft contact force between every pair of entities
        delta = self.pos[:, :, None] - self.pos[:, None, :]  # (E, 6, 6, 2), entity i minus entity j
        dist = np.linalg.norm(delta, axis=-1)
        self_pair = np.eye(6, dtype=bool)
        dist = np.where(self_pair, 1.0, dist)  # an entity exerts no force on itself
        k = self.contact_margin
        penetration = k * np.logaddexp(0, -(dist - self.size[:, None] - self.size[None, :]) / k)
        pair_force = self.contact_force * delta / dist[..., None] * penetration[..., None]
        force += np.where(self_pair[..., None], 0.0, pair_force).sum(axis=2)  # force on i from all j
        # integrate movable entities (mass 1): damping, force, speed limit
        self.vel = self.vel * (1 - self.damping) + force[:, :4] * self.dt
        speed = np.linalg.norm(self.vel, axis=-1, keepdims=True)
        limit = self.max_speed[:, None]
        self.vel = np.where(speed > limit, self.vel / np.maximum(speed, 1e-12) * limit, self.vel)
        self.pos[:, :4] += self.vel * self.dt
        touching = np.linalg.norm(self.pos[:, :3] - self.pos[:, None, 3], axis=-1) < self.size[0] + self.size[3]
        captures = touching.sum(axis=1)
        rewards = (self.capture_reward * captures).astype(np.float32)
        self.returns += rewards
        self.lengths += 1
        terminated = np.zeros(self.num_envs, bool)
        truncated = self.lengths >= self.episode_limit
        final_state = self._state()
        info = {"final_obs": self.observe(final_state), "final_state": final_state,
                "episode_return": self.returns.copy(), "episode_length": self.lengths.copy()}
        if truncated.any():
            self._reset_worlds(np.flatnonzero(truncated))
            state = self._state()
        else:
            state = final_state
        return self.observe(state), state, rewards, terminated, truncated, info

    def render(self) -> np.ndarray:
        """An RGB frame (H, W, 3) of world 0: the predators (red) with their view radius, the prey (green) and
        the landmarks (grey)."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        if not hasattr(self, "canvas"):
            self.canvas = FigureCanvasAgg(Figure(figsize=(4, 4), dpi=80))
            self.axes = self.canvas.figure.add_axes((0, 0, 1, 1))
        ax = self.axes
        ax.clear()
        ax.set_xlim(-1.6, 1.6), ax.set_ylim(-1.6, 1.6), ax.set_aspect("equal"), ax.axis("off")
        for i, (x, y) in enumerate(self.pos[0]):
            color = "tab:red" if i < 3 else "tab:green" if i == 3 else "0.6"
            ax.add_patch(Circle((x, y), self.size[i], color=color))
            if i < 3:
                ax.add_patch(Circle((x, y), self.view_radius, fill=False, ls="--", color="tab:red", lw=0.8))
        ax.text(-1.55, 1.45, f"step {self.lengths[0]}  return {self.returns[0]:.0f}", fontsize=9)
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def close(self):
        pass


def parse_task(task: str):
    """("mamujoco", robot, K or None) or ("pp", radius); raises ValueError listing the known tasks."""
    match = re.fullmatch(rf"({'|'.join(ROBOTS)})(?:-k(\d+))?", task)
    if match:
        return "mamujoco", match.group(1), None if match.group(2) is None else int(match.group(2))
    match = re.fullmatch(r"pp-(\d+(?:\.\d+)?)", task)
    if match:
        return "pp", float(match.group(1))
    raise ValueError(f"unknown task {task!r}: the paper's tasks are {', '.join(PAPER_TASKS)}; "
                     f"the general forms are {TASK_PATTERNS} with robot in {sorted(ROBOTS)}")


def agent_names(task: str) -> list[str]:
    """A name for each agent: the joints it drives (MaMuJoCo), or predator 1, 2, 3."""
    kind, *rest = parse_task(task)
    if kind == "pp":
        return [f"predator {i + 1}" for i in range(PredatorPrey.n_agents)]
    part = {"b": "back ", "f": "front "}  # HalfCheetah's bthigh is the back thigh
    return [", ".join(part[name[0]] + name[1:] if rest[0] == "hc" else name.removesuffix("_joint") for name in agent)
            for agent in ROBOTS[rest[0]].agents]


def evaluation_seed(seed: int) -> np.random.SeedSequence:
    """The seed of the evaluation environments of training seed `seed`. Dataset rollouts seed their
    environments with plain integers; a spawn key puts evaluation in a namespace no integer reaches, so
    no evaluation episode starts where a dataset episode did."""
    return np.random.SeedSequence(seed, spawn_key=(1,))


# MuJoCo's offscreen frames of make(render=True), from the robot's own camera that follows it ("track")
RENDER = {"render_mode": "rgb_array", "width": 480, "height": 320, "camera_name": "track"}


def make(task: str, num_envs: int = 1, seed: int | np.random.SeedSequence = 0, render: bool = False):
    """E environments of `task` stepping together; the same seed and actions give the same trajectory. With
    render, env.render() returns an RGB frame of environment 0, and env.fps its frames per second."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    kind, *rest = parse_task(task)
    if kind == "pp":
        return PredatorPrey(rest[0], num_envs, seed)
    robot, k = rest
    return MaMuJoCo(ROBOTS[robot], k, num_envs, seed, render)


if __name__ == "__main__":
    import time

    import tyro

    @dataclass
    class Args:
        """Print the sizes of each task and its environment steps per second with random actions."""

        tasks: tuple[str, ...] = PAPER_TASKS
        """task names (see the module docstring)"""
        num_envs: int = 32
        """environments stepping together"""
        steps: int = 200
        """batched steps to time"""
        seed: int = 0
        """seed of the environments and of the random actions"""

    args = tyro.cli(Args)
    print(f"{'task':8} {'agents':>6} {'obs':>4} {'state':>5} {'act':>3} {'limit':>5} {'env steps/s':>11}")
    for task in args.tasks:
        env, rng = make(task, args.num_envs, args.seed), np.random.default_rng(args.seed)
        env.reset()
        start = time.perf_counter()
        for _ in range(args.steps):
            env.step(rng.uniform(-1, 1, (env.num_envs, env.n_agents, env.act_dim)))
        steps_per_second = args.steps * args.num_envs / (time.perf_counter() - start)
        print(f"{task:8} {env.n_agents:6} {env.obs_dim:4} {env.state_dim:5} {env.act_dim:3} "
              f"{env.episode_limit:5} {steps_per_second:11.0f}")
