"""benchmark/report.py's figures, by what they draw: which files the report writes and links, each figure's name in
its title, the curves' legend entries, the Fig. 4 band's colour and the shades that tell settings and seeds apart.
Their look (sizes, widths, fonts, positions) is not pinned. Episodes are 500 steps; RAS(e; w) is the mean success of episodes e-w+1..e."""
from pathlib import Path

from conftest import write_run_folder
from test_pinned_report import report


def recorded_saves(monkeypatch) -> list:
    """report.save replaced by one that keeps (figure, path) and writes no PNG; the figure is closed as save does."""
    import matplotlib.pyplot as plt

    saved = []

    def save(fig, path: Path) -> Path:
        saved.append((fig, path))
        plt.close(fig)
        return path

    monkeypatch.setattr(report, "save", save)
    return saved


def title_words(fig) -> str:
    """The figure's title with its wrapping undone."""
    return " ".join(fig._suptitle.get_text().split())


def door_open_seed_curves(tmp_path, runs: list) -> tuple:
    """(marked curves, all lines) of the door-open panel of Fig. 3's style (per seed, w=2; tasks door-open then
    drawer-open) with the settings furl_scratch_rho0.05 then furl_stage1_rho0.05, from `runs`: [(task, setting,
    successes)], seed 0 each."""
    import matplotlib.pyplot as plt

    root = tmp_path / "runs"
    for task, setting, successes in runs:
        write_run_folder(root, task, setting, 0, successes)
    settings = report.by_setting(report.load_runs(root)[0])
    exp_names = ["furl_scratch_rho0.05", "furl_stage1_rho0.05"]
    fig = report.curves_figure(settings, exp_names, ["door-open", "drawer-open"], 2, "Fig. 3", per_seed=True)
    plt.close(fig)
    lines = fig.axes[0].get_lines()
    return [line for line in lines if line.get_marker() not in ("None", "", None)], lines


def test_report_writes_and_links_one_figure_per_ras_table_and_fig6(tmp_path, monkeypatch):
    """One seed on door-open of a row of every table (Table I's furl_scratch_rho0.05, Fig. 3's setting; sac and
    furl_rho0.05, Fig. 4's; the FuD-RL rows of Tables III-VII), of a setting outside the tables, and Fig. 6's run
    (fudrl_rho0.05_lam80 with both traces). The report writes, in this order: Fig. 3, Fig. 4, the curves of each RAS
    table (Tables II-VII; Table I is TTFS only and has none), the other settings' curves and Fig. 6, and its Figures
    section links each by its file name. Each curves figure's title opens with its name: a table's is the table's
    title up to its first comma (e.g. "Table II. FuRL rho sweep" of "Table II. FuRL rho sweep, RAS (%)"), the other
    settings' is "Other settings" (each followed by ": " and what is plotted); Fig. 6's names the run."""
    root = tmp_path / "runs"
    for exp_name in ("furl_scratch_rho0.05", "sac", "furl_rho0.05", "fudrl_generic_rho0.05_lam80",
                     "fudrl_nopos_rho0.05_lam80", "fudrl_generic_rho1.0_lam4", "fudrl_dironly_rho0.05_lam30",
                     "my_setting"):
        write_run_folder(root, "door-open", exp_name, 0, [0, 1])
    write_run_folder(root, "door-open", "fudrl_rho0.05_lam80", 0, [0, 1],
                     traces={"last_success": [0.9, 0.1], "last_failure": [0.1]})
    runs, _ = report.load_runs(root)
    saved = recorded_saves(monkeypatch)
    out = tmp_path / "out"
    text = report.build_report(runs, out, "paper", 2, 0.5, False, {}, ("fudrl_rho0.05_lam80", "door-open", None))
    files = ["fig3.png", "fig4.png"] + [f"curves_table{n}.png" for n in range(2, 8)] + ["curves_other.png",
                                                                                      "fig6.png"]
    assert [path for _, path in saved] == [out / name for name in files]
    assert ("### Figures\n\n" + "\n".join(f"![{name[:-4]}]({name})" for name in files)) in text
    names = ["Fig. 3: FuRL rho=0.05 from scratch", "Fig. 4", "Table II. FuRL rho sweep",
             "Table III. FuD-RL lambda sweep at rho=0.05", "Table IV. Task-specific vs. generic l_b",
             "Table V. Without r_P", "Table VI. rho * lam = 4",
             "Table VII. Directional input s_t + delta_s_t vs. delta_s_t only", "Other settings"]
    for (fig, path), name in zip(saved, names):
        assert title_words(fig).startswith(f"{name}: "), path.name
    fig6 = saved[-1][0]
    assert fig6.axes[0].get_title().startswith("Fig. 6: door-open, fudrl_rho0.05_lam80, seed 0\n")


def test_the_legend_has_a_ttfs_entry_only_where_a_ttfs_line_is_drawn(tmp_path):
    """A setting none of whose seeds succeeds draws no TTFS line, and the legend then has no TTFS entry: Fig. 4's
    style (mean over seeds) names only "sac (1 seed)", Fig. 3's (one line per seed) only the seed's own entry,
    "seed 0: no success in 2 episodes". With a success (sac [0, 1]) the entry "mean TTFS step" follows."""
    import matplotlib.pyplot as plt

    def legend(root: Path, exp_name: str, successes: list, per_seed: bool) -> list:
        write_run_folder(root, "door-open", exp_name, 0, successes)
        settings = report.by_setting(report.load_runs(root)[0])
        fig = report.curves_figure(settings, [exp_name], ["door-open"], 2, "F", per_seed=per_seed)
        plt.close(fig)
        return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]

    assert legend(tmp_path / "a", "sac", [0, 0], False) == ["sac (1 seed)"]
    assert legend(tmp_path / "b", "furl_scratch_rho0.05", [0, 0], True) == ["seed 0: no success in 2 episodes"]
    assert legend(tmp_path / "c", "sac", [0, 1], False) == ["sac (1 seed)", "mean TTFS step"]


def test_fig3_per_seed_plots_the_settings_after_the_first_in_each_panel(tmp_path):
    """Fig. 3's style with two settings on door-open, one seed each: furl_scratch_rho0.05 [0, 1] and
    furl_stage1_rho0.05 [1, 1]; w=2: the second setting's seed is drawn too, its RAS 100, 100 % at steps 500 and
    1,000 (after the first's 0, 50 %), and its TTFS line at step 500 beside the first's at 1,000."""
    curves, lines = door_open_seed_curves(tmp_path, [("door-open", "furl_scratch_rho0.05", [0, 1]),
                                                     ("door-open", "furl_stage1_rho0.05", [1, 1])])
    assert [list(c.get_ydata()) for c in curves] == [[0, 50], [100, 100]]
    assert [list(c.get_xdata()) for c in curves] == [[500, 1000], [500, 1000]]
    assert sorted(line.get_xdata()[0] for line in lines if line not in curves) == [500, 1000]


def test_fig4_band_is_in_its_settings_colour(tmp_path):
    """Fig. 4's style, sac with two seeds ([0, 1] and [0, 0]): the band from the lowest to the highest seed is drawn
    in sac's colour, tab:green (the colour of its mean curve), not in the axes' next default colour."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb

    root = tmp_path / "runs"
    write_run_folder(root, "door-open", "sac", 0, [0, 1])
    write_run_folder(root, "door-open", "sac", 1, [0, 0])
    settings = report.by_setting(report.load_runs(root)[0])
    fig = report.curves_figure(settings, ["sac"], ["door-open"], 2, "Fig. 4")
    plt.close(fig)
    (band,) = [c for c in fig.axes[0].collections if len(c.get_paths())]
    assert [tuple(rgba[:3]) for rgba in band.get_facecolor()] == [to_rgb("tab:green")]


def test_a_setting_without_runs_on_a_task_leaves_the_next_settings_curves_on_that_panel(tmp_path):
    """furl_scratch_rho0.05 ran on drawer-open only, furl_stage1_rho0.05 on door-open ([1, 1], w=2): both tasks get
    a panel, and the door-open one skips the first setting and still draws the second's seed, 100, 100 % at steps
    500 and 1,000."""
    curves, _ = door_open_seed_curves(tmp_path, [("drawer-open", "furl_scratch_rho0.05", [0, 1]),
                                                 ("door-open", "furl_stage1_rho0.05", [1, 1])])
    assert [list(c.get_ydata()) for c in curves] == [[100, 100]]
    assert [list(c.get_xdata()) for c in curves] == [[500, 1000]]


def test_settings_of_a_family_get_evenly_spaced_shades_of_its_colormap():
    """Three FuD-RL settings and two FuRL ones: the n settings of a family take its colormap (Reds, Blues) at
    0.45 + 0.5 * i / (n + 1), i = 1..n (0.575, 0.7 and 0.825; 0.6167 and 0.7833), a shade each; sac is tab:green
    and the first setting of no family tab10's first colour."""
    import matplotlib

    reds = matplotlib.colormaps["Reds"]
    blues = matplotlib.colormaps["Blues"]
    got = report.colors(["fudrl_rho0.05_lam80", "furl_rho0.05", "sac", "fudrl_rho0.05_lam40", "other",
                         "furl_rho0.1", "fudrl_rho0.1_lam80"])  # fmt: skip
    assert got == {"fudrl_rho0.05_lam80": reds(0.575), "fudrl_rho0.05_lam40": reds(0.7),
                   "fudrl_rho0.1_lam80": reds(0.825), "furl_rho0.05": blues(0.45 + 0.5 / 3),
                   "furl_rho0.1": blues(0.45 + 1 / 3), "sac": "tab:green",
                   "other": matplotlib.colormaps["tab10"].colors[0]}  # fmt: skip


def test_settings_of_no_family_take_tab10s_colours_in_turn_however_many():
    """Twelve settings of no family beside eleven FuD-RL ones: the twelve take tab10's ten colours in order, then its
    first two again (the FuD-RL settings take none of them), and the eleven get eleven different reds."""
    import matplotlib

    tab10 = matplotlib.colormaps["tab10"].colors
    fudrl = [f"fudrl_rho0.05_lam{lam}" for lam in range(11)]
    others = [f"other{i}" for i in range(12)]
    got = report.colors([name for pair in zip(fudrl, others) for name in pair] + others[11:])
    assert [got[e] for e in others] == list(tab10) + list(tab10[:2])
    assert len({got[e] for e in fudrl}) == 11


def test_per_seed_curves_get_evenly_spaced_blues(tmp_path):
    """Fig. 3's style, one setting with three seeds on door-open: seed j's curve (j = 1..3 in the order the runs
    load, by seed) is Blues at 0.45 + 0.5 * j / 4 (0.575, 0.7, 0.825), so the seeds differ in shade."""
    import matplotlib
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    root = tmp_path / "runs"
    for seed in range(3):
        write_run_folder(root, "door-open", "furl_scratch_rho0.05", seed, [0, 1])
    settings = report.by_setting(report.load_runs(root)[0])
    fig = report.curves_figure(settings, ["furl_scratch_rho0.05"], ["door-open"], 2, "Fig. 3", per_seed=True)
    plt.close(fig)
    curves = [line for line in fig.axes[0].get_lines() if line.get_marker() not in ("None", "", None)]
    blues = matplotlib.colormaps["Blues"]
    assert [to_rgba(c.get_color()) for c in curves] == [blues(0.575), blues(0.7), blues(0.825)]


def test_fig4_band_runs_from_the_lowest_to_the_highest_seed(tmp_path):
    """Fig. 4's style, w=2, sac with seeds [1, 1, 1] and [0, 1, 1]: RAS is 100, 100, 100 % and 0, 50, 100 %, so at
    the episodes' end steps 500, 1,000 and 1,500 the band runs from 0, 50 and 100 % (its lower edge) up to 100 %."""
    import matplotlib.pyplot as plt

    root = tmp_path / "runs"
    write_run_folder(root, "door-open", "sac", 0, [1, 1, 1])
    write_run_folder(root, "door-open", "sac", 1, [0, 1, 1])
    settings = report.by_setting(report.load_runs(root)[0])
    fig = report.curves_figure(settings, ["sac"], ["door-open"], 2, "Fig. 4")
    plt.close(fig)
    (band,) = [c for c in fig.axes[0].collections if len(c.get_paths())]
    edges = {}
    for x, y in band.get_paths()[0].vertices:
        edges.setdefault(float(x), set()).add(round(float(y), 9))
    assert {x: (min(ys), max(ys)) for x, ys in edges.items()} == {500: (0, 100), 1000: (50, 100), 1500: (100, 100)}
