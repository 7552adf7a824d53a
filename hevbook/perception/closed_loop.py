"""Closing the loop: world-frame teams that act on HEV-CVT's predicted map.

The paper's third step, described there but never measured: the agents' cameras go through the
perception model, and the team acts on the predicted world-centric map instead of the simulator's
grid. :class:`PredictedMapObserver` builds those observations; :class:`ClosedLoopTeam` wraps a
trained team with it; :func:`evaluate_closed_loop` plays the same evaluation episodes with the
ground-truth grid, with the predicted map, and with the predicted channels left empty.

How a predicted map becomes an observation (a design; the paper gives only the threshold):

* every live agent's cameras are rendered, the model predicts probabilities on its map (64 x 64,
  or 64 x 128), they are thresholded at 0.4 (the paper's threshold) and max-pooled to the RL grid
  (32 x 32, or 32 x 64): an RL cell is occupied when any of its map cells is. With the ground
  truth in place of the prediction this rebuilds the simulator's channels cell for cell (the
  tests check it);
* a channel named like a class of the model takes the prediction (Push Block: ``block``,
  ``goal``; Dungeon Escape: ``key``, ``dragon``; Planar Construction: ``puck``) at the value the
  env gives an object of that class; where the env grades a class (Push Block's blocks by size,
  Planar Construction's placed pucks at 0.5) the map does not, and the value of the first
  kind (a size-1 block, a free puck) is used;
* ``allies`` is the predicted ``agent`` channel without the agent's own cells: the map holds
  agents without names, and an agent is told which cells are its own;
* everything else comes from the simulator: ``self`` (the one pose-like input, as above), and the
  static or given parts of the scene that the model is not asked for (walls; Dungeon Escape's door
  and portal; Planar Construction's target points).

Which models: the paper's variant (``grounding="none"``) and the grounded model
(``grounding="estimated"``), both given camera images, intrinsics, rotations and which cameras
are live, never a pose: the grounded model estimates its agents' poses from its own cameras. The
true-pose ceiling (``grounding="true"``) reads the recorded poses and is refused
(:func:`check_loop_model`), as is a model that predicts another frame's maps.
"""

from __future__ import annotations

import numpy as np
import torch

#: the paper's threshold on predicted probabilities.
THRESHOLD = 0.4
#: the variants :func:`evaluate_closed_loop` plays.
VARIANTS = ("ground_truth", "predicted", "blind")


def pool_to_grid(occupancy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Max-pool ``(C, H, W)`` occupancy to ``(C, h, w)`` with ``H, W`` multiples of ``h, w``.

    Args:
        occupancy: 0/1 (or boolean) maps.
        shape: ``(h, w)`` of the grid.

    Returns:
        float32 ``(C, h, w)``: 1 where any cell of the block is occupied.

    Raises:
        ValueError: when the map is not a whole multiple of the grid.
    """
    c, H, W = occupancy.shape
    h, w = shape
    if H % h or W % w:
        raise ValueError(f"a {H} x {W} map does not pool to a {h} x {w} grid; allowed: a map "
                         f"whose sides are whole multiples of the grid's")
    blocks = occupancy.reshape(c, h, H // h, w, W // w)
    return blocks.max(axis=(2, 4)).astype(np.float32)


def check_loop_model(model) -> None:
    """Check that a model can drive the closed loop: it is given nothing but camera images, so
    it must not need a pose, and the team reads a world-centric map.

    Args:
        model: a :class:`~hevbook.perception.model.HEVCVT`.

    Raises:
        ValueError: a model with ``grounding="true"`` (the true-pose ceiling, analysis only),
            or one whose map frame is not the world.
    """
    config = model.config
    if config.grounding == "true":
        raise ValueError("a model with grounding='true' reads the simulator's recorded poses; "
                         "the closed loop gives a model camera images only; allowed: "
                         "grounding 'none' or 'estimated'")
    if config.grounding != "none" and config.map_frame != "world":
        raise ValueError(f"this grounded model predicts {config.map_frame!r} maps; the closed "
                         f"loop's team acts on world-frame maps (a model trained with "
                         f"target='world')")


def _channel_value(channel) -> float:
    """The value of the first kind a channel shows (1 for the agent channels)."""
    return float(next(iter(channel.kinds.values()))) if channel.kinds else 1.0


class PredictedMapObserver:
    """World-frame observations from a predicted map (module docstring).

    Args:
        env: a world-frame hevbook env (the one the team plays).
        classes: the model's class names, in the order of its output channels (its dataset's
            ``manifest["classes"]``).

    Raises:
        ValueError: an env of another frame, or classes that are not the env's ground truth.
    """

    def __init__(self, env, classes):
        if env.frame != "world":
            raise ValueError(f"the predicted map is world-centric; the team's env must be in the "
                             f"world frame, got frame {env.frame!r}")
        gt = [c.name for c in env.GT_CHANNELS]
        if list(classes) != gt:
            raise ValueError(f"the model predicts {list(classes)}; {env.NAME}'s ground truth is "
                             f"{gt}")
        self.env = env
        self.classes = list(classes)
        self.channels = [c.name for c in env.RL_CHANNELS]
        self.values = {c.name: _channel_value(c) for c in env.RL_CHANNELS}
        #: the observation channels that the prediction replaces.
        self.predicted_channels = [c for c in self.channels
                                   if c in self.classes or (c == "allies" and "agent" in classes)]

    def observations(self, occupancy: np.ndarray | None, truth: dict) -> dict:
        """Observations of the live agents with the predicted channels replaced.

        Args:
            occupancy: the thresholded map ``(classes, H, W)``, or ``None`` to leave the
                predicted channels empty (the ``blind`` variant).
            truth: the simulator's observations, ``{agent: (channels, h, w)}``.

        Returns:
            ``{agent: (channels, h, w)}`` float32.
        """
        out = {}
        for agent, grid in truth.items():
            obs = grid.copy()
            shape = grid.shape[1:]
            pooled = None if occupancy is None else pool_to_grid(occupancy, shape)
            for k, name in enumerate(self.channels):
                if name not in self.predicted_channels:
                    continue
                if pooled is None:
                    obs[k] = 0.0
                elif name == "allies":
                    own = grid[self.channels.index("self")] > 0
                    agents = pooled[self.classes.index("agent")] > 0
                    obs[k] = (agents & ~own).astype(np.float32) * self.values[name]
                else:
                    obs[k] = pooled[self.classes.index(name)] * self.values[name]
            out[agent] = obs
        return out


class ClosedLoopTeam:
    """A world-frame team that acts on HEV-CVT's map of the live agents' camera images.

    Args:
        team: ``team(env, observations) -> actions``, trained on ground-truth grids.
        model: a trained :class:`~hevbook.perception.model.HEVCVT` (world target, same env and
            options as the team's; its camera count is the env's agents times cameras each).
        env: the world-frame env.
        classes: the model's classes.
        image_size: ``(width, height)`` of the camera images the model was trained on.
        threshold: the probability above which a map cell counts as occupied.
        variant: ``"predicted"``, or ``"blind"`` (the predicted channels left empty; the
            cameras are not rendered).

    Raises:
        ValueError: a bad variant or threshold, or a model the loop cannot drive
            (:func:`check_loop_model`).
    """

    def __init__(self, team, model, env, classes, image_size, threshold: float = THRESHOLD,
                 variant: str = "predicted"):
        from ..render.camera import CameraRig
        from ..render.raster import SceneRenderer

        if variant not in ("predicted", "blind"):
            raise ValueError(f"unknown variant {variant!r}; allowed: 'predicted', 'blind'")
        if not 0.0 < float(threshold) < 1.0:
            raise ValueError(f"threshold must lie in (0, 1), got {threshold!r}")
        check_loop_model(model)
        self.team, self.model, self.env = team, model, env
        self.threshold, self.variant = float(threshold), variant
        self.observer = PredictedMapObserver(env, classes)
        self.rig = CameraRig.for_env(env, image_size=tuple(image_size))
        self.cpa = int(self.rig.n_cameras)
        K = torch.as_tensor(np.asarray(self.rig.camera.K), dtype=torch.float32)
        R = torch.as_tensor(np.asarray(self.rig.rotations()), dtype=torch.float32)
        n = env.n_agents * self.cpa
        self.intrinsics = K.expand(1, n, 3, 3).contiguous()
        self.rotations = R.repeat(env.n_agents, 1, 1).unsqueeze(0).contiguous()
        self.width, self.height = (int(v) for v in image_size)
        self.renderer = SceneRenderer(env, self.rig)  # draws the env's state at each call
        #: the thresholded map of the last decision (``None`` when blind).
        self.last_map = None

    def camera_images(self):
        """The live agents' camera images of the current scene as the model takes them:
        ``(1, cameras, 3, H, W)`` float in [0, 1] and ``(1, cameras)`` validity (removed
        agents' cameras are blank and invalid)."""
        env = self.env
        n = env.n_agents * self.cpa
        images = np.zeros((n, self.height, self.width, 3), dtype=np.uint8)
        valid = np.zeros(n, dtype=bool)
        for name, views in self.renderer.render_all().items():
            i = env.agent_name_mapping[name]
            images[i * self.cpa:(i + 1) * self.cpa] = views
            valid[i * self.cpa:(i + 1) * self.cpa] = True
        x = torch.from_numpy(images).permute(0, 3, 1, 2).to(torch.float32).div_(255.0)
        return x.unsqueeze(0), torch.from_numpy(valid).unsqueeze(0)

    def predict_map(self) -> np.ndarray:
        """The thresholded map of the current scene, ``(classes, H, W)`` uint8, from the camera
        images alone (no pose is passed: a grounded model estimates its own)."""
        images, valid = self.camera_images()
        device = next(self.model.parameters()).device
        with torch.no_grad():
            p = torch.sigmoid(self.model(images.to(device), self.intrinsics.to(device),
                                         self.rotations.to(device), valid.to(device)))[0]
        return (p.cpu().numpy() > self.threshold).astype(np.uint8)

    def __call__(self, env, observations):
        occupancy = self.predict_map() if self.variant == "predicted" else None
        self.last_map = occupancy
        return self.team(env, self.observer.observations(occupancy, observations))


def evaluate_closed_loop(env, make_team, model, classes, image_size, episodes: int,
                         seed: int, threshold: float = THRESHOLD, variants=VARIANTS,
                         progress: bool = False) -> dict:
    """Play the same evaluation episodes with ground-truth, predicted and blind observations.

    Args:
        env: the world-frame env (the team's env and preset).
        make_team: ``make(seed) -> team``, as :func:`hevbook.marl.evaluate.load_team` gives.
        model: the trained HEV-CVT.
        classes: its classes.
        image_size: its camera image size.
        episodes: evaluation episodes per variant.
        seed: the first evaluation seed.
        threshold: the map threshold.
        variants: a subset of :data:`VARIANTS`.
        progress: print a line per variant.

    Returns:
        ``{variant: {"summary", "episodes"}}`` as
        :func:`~hevbook.marl.evaluate.evaluate_policy_factory` gives, plus, for ``predicted``,
        ``map_iou``: the IoU at the threshold of the maps the team acted on, pooled over the
        episodes' decisions and per class.

    Raises:
        ValueError: an unknown variant, or a model the loop cannot drive
            (:func:`check_loop_model`; before any episode is played).
    """
    from ..marl.evaluate import evaluate_policy_factory
    from .metrics import IoUMeter

    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; allowed: {list(VARIANTS)}")
    check_loop_model(model)
    was_training = model.training
    model.eval()
    out = {}
    try:
        for variant in variants:
            meter = IoUMeter(classes, (threshold,))

            def make(s, variant=variant, meter=meter):
                team = make_team(s)
                if variant == "ground_truth":
                    return team
                loop = ClosedLoopTeam(team, model, env, classes, image_size, threshold, variant)

                def act(env_, obs):
                    actions = loop(env_, obs)
                    if loop.last_map is not None:
                        truth = env_.ground_truth("world")
                        meter.update(torch.from_numpy(loop.last_map[None].astype(np.float32)),
                                     torch.from_numpy(truth[None]))
                    return actions
                return act

            result = evaluate_policy_factory(env, make, episodes, seed)
            if variant == "predicted":
                iou = meter.compute()
                result["map_iou"] = {k: float(v) for k, v in iou.items()
                                     if k.startswith("iou@")}
            out[variant] = result
            if progress:
                s = result["summary"]
                print(f"{variant:<13} success {s['success_rate']:.2f}, length "
                      f"{s['length_mean']:.1f}", flush=True)
    finally:
        model.train(was_training)
    return out
