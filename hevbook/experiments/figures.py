"""The figures of chapters 6 and 7: the grids' results and predictions, at the page's width.

Each function draws one figure no wider than :data:`~hevbook.render.figures.PAGE_WIDTH_IN`,
one dataset or env at a time (four datasets side by side would shrink every label to a few
pixels on the page), with a legend of the class colours wherever maps are shown.
"""

from __future__ import annotations

import numpy as np

from ..render.figures import PAGE_WIDTH_IN, class_legend, reserve_legend_space
from ..render.grids import grid_rgb
from .findings import FRAME_TITLES, column_title
from .run_specs import FRAMES, marl_column_name, marl_row_name

#: the threshold at which a predicted probability counts as occupied (the tables' IoU at 0.4).
THRESHOLD = 0.4


def plot_perception_classes(row: dict, ax) -> None:
    """One Table 2 row as bars: the pooled IoU at 0.4 and each class's, per frame, IQM over
    seeds with its 95 % interval, and the map prior of each as a black tick.

    Args:
        row: a row of :func:`~hevbook.experiments.tables.perception_table`.
        ax: the matplotlib axes.
    """
    keys = ["iou@0.4"] + [f"iou@0.4/{c}" for c in row["classes"]]
    labels = ["pooled"] + list(row["classes"])
    width = 0.26
    for k, frame in enumerate(FRAMES):
        cell = row["cells"].get(frame)
        if cell is None:
            continue
        x = np.arange(len(keys)) + (k - 1) * width
        iqm = np.array([cell["model"][key]["iqm"] for key in keys])
        err = np.array([[cell["model"][key]["iqm"] - cell["model"][key]["low"],
                         cell["model"][key]["high"] - cell["model"][key]["iqm"]]
                        for key in keys]).T
        ax.bar(x, iqm, width, yerr=err, capsize=2, label=f"HEV-CVT, {FRAME_TITLES[frame]}")
        prior = [cell["prior"][key]["iqm"] for key in keys]
        ax.scatter(x, prior, marker="_", s=250, color="black", zorder=3,
                   label="map prior" if k == 0 else None)
    ax.set_xticks(np.arange(len(keys)), labels)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("IoU at 0.4")


def perception_classes_figure(table: dict, name: str):
    """The IoU bars of one dataset of Table 2 (:func:`plot_perception_classes`), legend beside.

    Args:
        table: from :func:`~hevbook.experiments.tables.perception_table`.
        name: a dataset (a row of the table).

    Returns:
        The figure.

    Raises:
        KeyError: for a dataset that is not a row of the table.
    """
    import matplotlib.pyplot as plt

    if name not in table["rows"]:
        raise KeyError(f"no dataset {name!r} in Table 2; rows: {sorted(table['rows'])}")
    fig, ax = plt.subplots(figsize=(PAGE_WIDTH_IN, 3.3))
    plot_perception_classes(table["rows"][name], ax)
    ax.set_title(f"{name}: IoU per class, IQM over seeds with 95 % intervals")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    return fig


def prediction_example_figure(name: str, examples: dict, scene: int | None = None):
    """One stored scene of a dataset: the cameras on top, then per frame the ground truth over
    the prediction thresholded at :data:`THRESHOLD`, and a legend of the classes.

    Args:
        name: the dataset's name (for the title).
        examples: from :func:`~hevbook.experiments.examples.read_examples`.
        scene: which stored scene (default: the middle one).

    Returns:
        The figure.

    Raises:
        ValueError: for a scene index outside the stored scenes.
    """
    import matplotlib.pyplot as plt

    from ..render.camera import views_montage

    n = len(examples["samples"])
    k = n // 2 if scene is None else scene
    if not 0 <= k < n:
        raise ValueError(f"scene {scene!r} out of range: {n} scenes stored")
    cpa = examples["cameras_per_agent"]
    cameras = views_montage(examples["images"][k], cpa if cpa > 1 else 3)
    maps = [examples["frames"].get(f) for f in FRAMES]
    shape = next(c["target"][k].shape for c in maps if c is not None)
    map_h = PAGE_WIDTH_IN / 3 * shape[1] / shape[2]
    cam_h = min(2.6, PAGE_WIDTH_IN * cameras.shape[0] / cameras.shape[1])
    fig = plt.figure(figsize=(PAGE_WIDTH_IN, cam_h + 2 * map_h + 1.4))
    spec = fig.add_gridspec(3, 3, height_ratios=[cam_h, map_h, map_h])
    ax = fig.add_subplot(spec[0, :])
    ax.imshow(cameras)
    ax.set_title(f"{name}: what the cameras see (scene {k})")
    ax.set_axis_off()
    classes = []
    for j, (frame, cell) in enumerate(zip(FRAMES, maps)):
        for i, what in enumerate(("target", "probabilities")):
            a = fig.add_subplot(spec[1 + i, j])
            a.set_xticks([]), a.set_yticks([])
            if cell is None:
                a.set_title(f"{FRAME_TITLES[frame]}: not run")
                continue
            classes = list(cell["classes"])
            grid = cell[what][k] if what == "target" else (cell[what][k] >= THRESHOLD) * 1.0
            a.imshow(grid_rgb(grid, classes))
            a.set_title(f"{FRAME_TITLES[frame]}: {'truth' if what == 'target' else 'predicted'}")
    class_legend(fig, classes)
    reserve_legend_space(fig)
    return fig


def marl_row_figure(table: dict, name: str, curves: dict[str, list[dict]]):
    """One Table 3 row: the success rate while training (IQM over seeds with its band) beside
    the evaluation episode lengths (IQM and 95 % interval), one colour per frame. Where the
    runs train on a curriculum, a marker above the curves shows where each run moved on to its
    last stage (whose success then starts again from its first episodes).

    Args:
        table: from :func:`~hevbook.experiments.tables.marl_table`.
        name: a row of the table, or of its fair table (whose ablation columns are drawn
            beside the frames).
        curves: column -> the training curves of its runs (``result["train"]["curve"]`` as
            arrays), as :func:`marl_curves` gives them.

    Returns:
        The figure.

    Raises:
        KeyError: for a row that is not in the table.
    """
    import matplotlib.pyplot as plt

    from ..marl.plots import plot_intervals, plot_learning_curves

    rows = {**table["rows"], **(table.get("fair") or {}).get("rows", {})}
    if name not in rows:
        raise KeyError(f"no row {name!r} in Table 3; rows: {sorted(rows)}")
    row = rows[name]
    columns = [c for c in row["cells"] if curves.get(c)]
    groups = {column_title(c): curves[c] for c in columns}
    fig, (left, right) = plt.subplots(1, 2, figsize=(PAGE_WIDTH_IN, 3.4),
                                      gridspec_kw={"width_ratios": [1.25, 1]})
    from matplotlib.ticker import EngFormatter

    plot_learning_curves(groups, key="success", ax=left, ylabel="success rate")
    moved = False
    for line, c in zip(left.get_lines(), columns):  # a curriculum: where each run moved on
        steps = [curve["agent_steps"][curve["stage"] == np.nanmax(curve["stage"])][0]
                 for curve in curves[c] if "stage" in curve and np.nanmax(curve["stage"]) > 0]
        if steps:
            left.plot(steps, [1.05] * len(steps), "v", color=line.get_color(), ms=5, ls="")
            moved = True
    handles, labels = left.get_legend_handles_labels()
    left.get_legend().remove()  # one legend for both panels, below them
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), frameon=False)
    left.xaxis.set_major_formatter(EngFormatter(sep=""))  # 200k, not 200000
    left.set_ylim(-0.03, 1.1)
    left.set_title(f"{name} ({row['preset']}): training"
                   + ("\n(\u25bc: a run moves on to its last stage)" if moved else ""))
    plot_intervals({column_title(c): row["cells"][c]["length"]["runs"] for c in columns}, ax=right,
                   xlabel=f"episode length (limit {row['limit']})")
    right.set_title("evaluation")
    reserve_legend_space(fig)
    return fig


def marl_curves(results: list[dict], name: str) -> dict[str, list[dict]]:
    """The training curves of one Table 3 row's runs, per frame, missing values as NaN.

    Args:
        results: MARL results (:func:`~hevbook.experiments.tables.load_results`).
        name: a row of :func:`~hevbook.experiments.tables.marl_table` (``"push_block"``,
            ``"push_block-fixed"``, ...).

    Returns:
        frame -> one ``{column: array}`` per run.
    """
    out: dict[str, list[dict]] = {}
    for r in results:
        run = r["run"]
        if marl_row_name(run) != name:
            continue
        out.setdefault(marl_column_name(run), []).append(
            {k: np.array([np.nan if v is None else v for v in vals], dtype=float)
             for k, vals in r["train"]["curve"].items()})
    return out


def closed_loop_figure(step: int, views, truth, predicted, fed: dict[str, np.ndarray],
                       classes):
    """One decision of a closed-loop episode: the agents' views on top; below, the true map,
    the predicted map (thresholded) and the channels of one agent's observation that the map
    filled, with a legend of the classes.

    Args:
        step: the decision's index (for the title).
        views: ``(cameras, H, W, 3)`` or ``(cameras, 3, H, W)`` images, two cameras an agent.
        truth: the true world-centric map, ``(classes, H, W)``.
        predicted: the predicted map, ``(classes, H, W)`` in {0, 1}.
        fed: title -> ``(h, w)`` grid in [0, 1], the observation channels to show.
        classes: the map's class names.

    Returns:
        The figure.
    """
    import matplotlib.pyplot as plt

    from ..render.camera import views_montage

    montage = views_montage(np.asarray(views), 2)
    panels = 2 + len(fed)
    side = PAGE_WIDTH_IN / panels
    cam_h = min(3.0, PAGE_WIDTH_IN / 2 * montage.shape[0] / montage.shape[1])
    fig = plt.figure(figsize=(PAGE_WIDTH_IN, cam_h + side + 1.3))
    spec = fig.add_gridspec(2, panels, height_ratios=[cam_h, side])
    ax = fig.add_subplot(spec[0, :])
    ax.imshow(montage)
    ax.set_title(f"decision {step}: the agents' views (a row per agent)")
    ax.set_axis_off()
    pictures = [("true map", grid_rgb(truth, classes)),
                ("predicted", grid_rgb(np.asarray(predicted, dtype=np.float32), classes))]
    for j, (title, image) in enumerate(pictures):
        a = fig.add_subplot(spec[1, j])
        a.imshow(image)
        a.set_title(title)
        a.set_axis_off()
    for j, (channel, grid) in enumerate(fed.items()):
        a = fig.add_subplot(spec[1, 2 + j])
        a.imshow(grid, cmap="gray_r", vmin=0, vmax=1)
        a.set_title(channel)  # black where set, as chapter 2 draws channels
        a.set_xticks([]), a.set_yticks([])
    class_legend(fig, classes)
    reserve_legend_space(fig)
    return fig
