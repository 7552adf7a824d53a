"""Draw book/images/hevbook_scene.png: a Push Block scene from above and agent 0's grid in the
world, ego and ego-forward frames (the picture in README.md and on the title page).

Run from the repository root: ``python book/images/make_scene.py``.
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import hevbook  # noqa: E402
from hevbook.envs.heuristics import heuristic_policy  # noqa: E402
from hevbook.render import grid_rgb  # noqa: E402

SEED, STEPS = 4, 30

fig, axes = plt.subplots(1, 4, figsize=(12, 3.3))
env = hevbook.make_env("push_block", render_mode="rgb_array")
obs, _ = env.reset(seed=SEED)
policy = heuristic_policy("push_block")
for _ in range(STEPS):
    obs, *_ = env.step(policy(env, obs))
axes[0].imshow(env.render())
axes[0].set_title("the arena (debug view)", fontsize=10)
for k, frame in enumerate(hevbook.FRAMES):
    grid = env.grid_observation("agent_0", frame)
    axes[k + 1].imshow(grid_rgb(grid, env.sensor.channel_names, cell_px=8))
    axes[k + 1].set_title(f"agent 0, {frame} grid", fontsize=10)
for ax in axes:
    ax.set_axis_off()
fig.suptitle("hevbook: Cooperative Push Block and the three grid frames", fontsize=11)
fig.tight_layout()
fig.savefig("book/images/hevbook_scene.png", dpi=90)
print("wrote book/images/hevbook_scene.png")
