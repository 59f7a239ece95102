"""experiments.paper: the paper's Table 1 as transcribed, every campaign file against the paper's
grids, the queue's order, and the page from no runs and from two tiny campaigns run end to end
(numbers against the runs' summary.json, pending jobs and hours against the plan)."""
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from adaptive_q import config as config_lib
from adaptive_q.data import generate_random, write_d4rl
from experiments.campaign import grid
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.campaign import plan as planner
from experiments.paper import cells, layout, numbers, page, queue

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = "/work/shared/paper/adaptive_q_learning.md"
# The paper's Table 1 body, copied verbatim from its text: a row of tab-separated fields (tasks,
# GCQL, CQL, REDQ, AWAC) per dataset kind.
TABLE1_ROWS = (
    ("walker2d-random hopper-random halfcheetah-random", "53±27 84±40 100±2",
     r"$16\pm9 \\ 11\pm1 \\ 46\pm4$", r"$19\pm 3$ $12\pm 17$ $34\pm 1$", "12 63 53"),
    ("walker2d-medium hopper-medium halfcheetah-medium", r"$94{\pm}6$ 105 ${\pm}1$ 66 ${\pm}3$",
     r"$83 \pm 1$ 100 $\pm 1$ 42 $\pm 0$", r"$5\pm 3 \\ 3\pm 1 \\ 46\pm 1$", "80 91 41"),
    ("walker2d-expert hopper-expert halfcheetah-expert",
     r"$117{\pm}2 \\ 114{\pm}1 \\ 110{\pm}0$", r"$113\pm 1$ $113\pm 1$ $108\pm 1$",
     r"$6{\pm}1 \\ 12{\pm}6 \\ 1{\pm}0$", "103 112 106"),
    ("walker2d-medium-expert hopper-medium-expert halfcheetah-medium-expert",
     "117±4 115±1 107±1", r"$113\pm1 \\ 114\pm0 \\ 95\pm2$",
     r"$12\pm 3 \\ 40\pm 15 \\ 9\pm 3$", "78 112 41"),
    ("walker2d-medium-replay hopper-medium-replay halfcheetah-medium-replay",
     r"$114{\pm}6$ 96 ${\pm}9$ 59 ${\pm}2$", r"$64\pm 5$ $39\pm 4$ $50\pm 0$",
     r"$53 \pm 11$ $38 \pm 9$ $50 \pm 1$", "- -"),
)


def test_table1_numbers_are_the_papers():
  """Every entry of numbers.TABLE1 read back from the table's text, in the paper's row order."""
  if os.path.isfile(PAPER):
    text = open(PAPER).read()
    assert all("\t".join(row) + "\n" in text for row in TABLE1_ROWS)
  parsed = {}
  for names, *methods in TABLE1_ROWS:
    clean = [re.sub(r"[${}\\]", " ", m).replace("pm", "±") for m in methods]
    pairs = [[tuple(map(int, p)) for p in re.findall(r"(\d+)\s*±\s*(\d+)", m)] for m in clean[:3]]
    awac = [int(x) for x in re.findall(r"\d+", clean[3])] or [None] * 3
    for k, task in enumerate(names.split()):
      parsed[task.replace("-", "_")] = {"gcql": pairs[0][k], "cql": pairs[1][k],
                                        "redq": pairs[2][k], "awac": awac[k]}
  assert list(parsed) == list(numbers.TABLE1) and parsed == numbers.TABLE1
  assert numbers.table1_text("hopper_random", "redq") == "12±17"
  assert numbers.table1_text("hopper_random", "awac") == "63"
  assert numbers.table1_text("hopper_medium_replay", "awac") == ""


ENVS = ("walker2d", "hopper", "halfcheetah")
KINDS = ("random", "medium", "expert", "medium_expert", "medium_replay")
ALL = {f"{e}_{k}" for e in ENVS for k in KINDS}
WALKER = {f"walker2d_{k}" for k in KINDS}
# The paper's grids (sections 4.1, 5.2-5.4, appendices A-F): tasks, columns with the overrides of
# their own, seeds.
GRIDS = {
    "table1": (ALL, {a: {} for a in ("gcql", "cql", "redq", "awac")}, 5),
    "table1_random": ({f"{e}_random" for e in ENVS}, {a: {} for a in ("gcql", "cql", "redq")}, 5),
    "table1_awac": (ALL, {"awac": {}}, 5),
    "fig2": ({"hopper_medium_replay"}, {"cql": {}, "redq": {}}, 5),
    "fig3": (WALKER, {a: {} for a in ("gcql", "gcql_we", "gcql_wo", "gcql_wg", "gcql_wc")}, 3),
    "fig5": (WALKER, {"gcql": {}, "gcql_i2e5": {"t_initial": 200_000},
                      "gcql_i5e4": {"t_initial": 50_000}, "gcql_o2e4": {"t_offline": 20_000},
                      "gcql_o5e3": {"t_offline": 5_000, "updates_per_call": 5_000}}, 3),
    "fig6": (WALKER, {"gcql": {}, **{f"gcql_p{p}": {"online_prob": p}
                                     for p in (0.3, 0.4, 0.6, 0.7)}}, 3),
    "fig7": ({f"halfcheetah_{k}" for k in KINDS},
             {a: {} for a in ("gcql", "gcql_wg", "gcql_wgo", "cql")}, 3),
    "fig8": ({f"{e}_{k}" for e in ENVS for k in ("random", "medium", "medium_replay")},
             {"td3bc": {}, "td3bc_gc": {}}, 3),
    "fig9": ({f"{e}_{k}" for e in ENVS for k in ("random", "medium", "medium_expert",
                                                  "medium_replay")},
             {"gcql": {}, "off2on": {}}, 4),
    "fig10": (ALL, {"gcql": {}, "cql": {}, "redq_online": {}}, 5),
}


def test_every_campaign_file_is_the_papers_grid():
  """Each file in experiments/campaigns loads (tasks, presets, overrides, reuse checked) and is
  the paper's grid: its tasks, methods, the values a variant changes and nothing else, seeds,
  the paper profile (section 5.1's schedule, no per-task values)."""
  files = sorted(f[:-3] for f in os.listdir(campaign_spec.CAMPAIGN_DIR) if f.endswith(".py"))
  assert files == sorted(GRIDS)
  for name, (tasks, columns, seeds) in GRIDS.items():
    c = campaign_spec.load_campaign(name)
    assert (set(c.tasks), len(c.tasks), set(c.columns), c.seeds) == (
        tasks, len(tasks), set(columns), tuple(range(seeds))), name
    assert (c.profile, c.overrides, c.datasets) == ("paper", {}, {}), name
    for column, own in columns.items():
      assert c.overrides_of(column) == own, (name, column)
      for task in c.tasks:
        want = config_lib.make_config(task, c.algo_of(column), "paper",
                                      overrides=config_lib.flag_overrides(own))
        assert c.config(task, column) == want, (name, column, task)
  s = campaign_spec.load_campaign("fig5").config("walker2d_medium", "gcql_o5e3").schedule
  assert (s.t_initial, s.t_online, s.t_offline, s.online_steps) == (100_000, 1000, 5000, 90_000)


def test_every_cell_on_the_page_is_planned_by_a_campaign_of_the_queue():
  in_queue = set(layout.QUEUE)
  assert len(in_queue) == len(layout.QUEUE) and in_queue == set(GRIDS)
  for exp in layout.PAPER:
    homes = grid.homes(campaign_spec.load_campaign(exp.campaign))
    assert {h.campaign for h in homes.values()} <= in_queue, exp.key
  c = campaign_spec.load_campaign("fig10")
  assert {str(grid.homes(c)[(t, "redq_online", 0)]) for t in c.tasks} == {
      f"fig10/{e}_random/redq_online" for e in ENVS}


def paper_model():
  """The time model of the 2026-12-13 H200 table (it measures gcql, cql and redq), whose
  figures the queue's tests assert; the planner's default table is tests/test_campaign.py's."""
  bench = os.path.join(REPO, "experiments/results/bench_updates_h200_2026-12-13.json")
  return timing.TimeModel.from_flags(bench, [], 0.75, 90, 150)


@pytest.fixture(scope="module")
def empty_queue(tmp_path_factory):
  """(results root with no runs, the paper's time model, the queue built there)."""
  root, model = str(tmp_path_factory.mktemp("empty") / "results"), paper_model()
  return root, model, queue.build(layout.QUEUE, root, 20 * 60, model)


def test_the_queue_runs_table1_then_the_figures_cheapest_first(empty_queue):
  """table1_random, table1, the figures by their planned GPU-hours (ties in the paper's order),
  table1_awac; the hours are the sums of the plans' job estimates."""
  root, model, entries = empty_queue
  for e in entries:
    jobs = planner.plan(e.campaign, root, 20 * 60, model)
    assert e.hours == pytest.approx(sum(j.estimate_s for j in jobs) / 3600)
    assert e.count("pending") == len(grid.own_cells(e.campaign))
  hours = {e.campaign.name: e.hours for e in entries}
  figures = [e.key for e in layout.PAPER if e.key.startswith("fig")]
  by_cost = sorted(figures, key=lambda f: (round(hours[f], 6), figures.index(f)))
  assert layout.QUEUE == ("table1_random", "table1", *by_cost, "table1_awac")
  assert hours["fig2"] == 0 and hours["table1_random"] == pytest.approx(372.4 / 60, abs=0.01)
  first = queue.next_job(entries)
  assert first[0].campaign.name == "table1_random" and first[1].workdir.endswith(
      "table1_random/hopper_random/gcql/s0")


def test_table1_marks_the_cells_outside_the_papers_std():
  """A Table 1 cell whose mean max score lies outside the paper's mean ± std is marked and
  listed under the table; inside it, or where the paper gives one number (AWAC), it is not."""
  exp = layout.PAPER[0]
  assert exp.table1
  campaign = campaign_spec.load_campaign(os.path.join(REPO, "experiments", "campaigns",
                                                      "table1.py"))
  table = {(t, c): cells.Cell(t, c, (0, 1), ()) for t in campaign.tasks for c in campaign.columns}
  done = {("hopper_random", "gcql"): [40.0, 40.0],      # 40 < 84 - 40 = 44: below
          ("walker2d_random", "gcql"): [20.0, 86.0],    # 53: the paper's mean, inside
          ("halfcheetah_random", "cql"): [50.0, 51.0],  # 50.5 > 46 + 4 = 50: above
          ("hopper_random", "awac"): [0.0, 1.0]}        # the paper's 63 has no std: unmarked
  for key, scores in done.items():
    table[key].done, table[key].max_scores = [0, 1], scores
  text = page.table1_markdown(exp, campaign, table)
  row = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in text.splitlines()
         if line.startswith("| ") and " | " in line}
  assert row["hopper-random"][0] == "40.0 ± 0.0 (2/2) ↓"
  assert row["walker2d-random"][0] == "53.0 ± 33.0 (2/2)"
  assert row["halfcheetah-random"][2] == "50.5 ± 0.5 (2/2) ↑"
  assert row["hopper-random"][6] == "0.5 ± 0.5 (2/2)"
  assert ("Outside it so far: hopper-random GCQL (below), halfcheetah-random CQL (above);"
          in text)
  assert numbers.outside("hopper_random", "gcql", 44.0) == ""  # the bound itself is inside
  table[("hopper_random", "gcql")].max_scores = [84.0, 84.0]
  table[("halfcheetah_random", "cql")].max_scores = [46.0, 46.0]
  assert "No cell done so far lies outside it." in page.table1_markdown(exp, campaign, table)


def test_the_page_renders_with_no_runs(empty_queue, tmp_path):
  root, model, entries = empty_queue
  out = str(tmp_path / "paper")
  text = page.render(list(layout.PAPER), entries, root, out, 20, model)
  assert open(f"{out}/README.md").read() == text
  rows = [line for line in text.splitlines() if line.startswith("| walker2d-random | ")]
  assert rows[0] == ("| walker2d-random | no runs (0/5) | 53±27 | no runs (0/5) | 16±9 | "
                     "no runs (0/5) | 19±3 | no runs (0/5) | 12 |")
  assert "| hopper-medium-replay | no runs (0/5) | 96±9 |" in text
  assert text.count("no runs (0/3)") == 5 * 5 + 5 * 5 + 5 * 5 + 5 * 4 + 9 * 2  # fig3/5/6/7/8
  table = [line for line in text.splitlines() if re.match(r"\| \d+ \| \w+ \| 0 / 0 / ", line)]
  assert [r.split(" | ")[1] for r in table] == list(layout.QUEUE)
  for row, e in zip(table, entries):
    assert f"| {len(e.jobs)} | {e.hours:.1f} |" in row
  assert "Next job: `python -m experiments.campaign run --campaign=table1_random " in text
  summary = json.load(open(f"{out}/paper.json"))
  assert [q["campaign"] for q in summary["queue"]] == list(layout.QUEUE)
  if os.path.isfile(f"{out}/table1.png"):
    assert all(os.path.getsize(f"{out}/{e.key}.png") > 0 for e in layout.PAPER)


TINY = dict(hidden_dims=[32, 32], batch_size=32, t_initial=50, t_online=100, t_offline=50,
            online_steps=200, updates_per_call=50, eval_episodes=1, online_capacity=200,
            t_start=50, env_backend="gymnasium")
MODEL = timing.TimeModel({("gcql", "float32"): {1: 10.0, 2: 16.0}}, 1.0, 1.0, 0.0)
RATES = ["--bench=", "--updates_per_s=gcql:1=10", "--updates_per_s=gcql:2=16", "--startup_s=1",
         "--efficiency=1", "--dataset_s=0", "--budget_min=0.5", "--minutes=10"]


def test_two_tiny_campaigns_run_into_the_page(tmp_path):
  """A Table-1-like campaign (gcql, 2 seeds) and a figure that reuses its gcql cells beside a
  variant (p = 0.3): run one, render, run the other, render. The page's numbers are the runs'
  summary.json, the figure's gcql column is the table's runs, the pending job and its minutes
  are the plan's."""
  data = tmp_path / "data"
  data.mkdir()
  dataset = str(data / "hopper_random_tiny.hdf5")
  write_d4rl(dataset, generate_random("hopper", 2000, seed=0), {"task": "hopper_random"})
  common = dict(tasks=["hopper_random"], algos=["gcql"], seeds=2, profile="quick",
                overrides=TINY, datasets={"hopper_random": dataset})
  table = tmp_path / "tiny_table.py"
  table.write_text(f"def get_config():\n  return {common!r}\n")
  figure = tmp_path / "tiny_fig.py"
  figure.write_text("def get_config():\n  return " + repr(dict(
      common, reuse=[str(table)],
      variants={"gcql_p0.3": dict(algo="gcql", overrides={"online_prob": 0.3})})) + "\n")
  root, out = str(tmp_path / "results"), str(tmp_path / "paper")
  exps = [layout.Experiment("tiny_table", "Table 1", str(table), "tiny", layout.LABELS,
                            table1=True),
          layout.Experiment("tiny_fig", "Figure 6", str(figure), "tiny",
                            dict(gcql="GCQL-0.5", **{"gcql_p0.3": "GCQL-0.3"}))]
  env = dict(os.environ, ADAPTIVE_Q_DATA=str(data),
             PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])

  def run(spec):
    done = subprocess.run([sys.executable, "-m", "experiments.campaign", "run",
                           f"--campaign={spec}", f"--results_root={root}", *RATES], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and done.stdout.count("rc=0") == 1, done.stdout + done.stderr

  def render():
    entries = queue.build([str(table), str(figure)], root, 30, MODEL)
    return entries, page.render(exps, entries, root, out, 0.5, MODEL)

  run(table)
  entries, text = render()
  summary = json.load(open(f"{root}/tiny_table/hopper_random/gcql/s0-1/summary.json"))
  best, final = (np.array(summary[k]["per_seed"]) for k in ("max_normalized_score",
                                                            "final_normalized_score"))
  ours = f"{best.mean():.1f} ± {best.std():.1f}"
  both = f"max {ours}, final {final.mean():.1f} ± {final.std():.1f} (2/2)"
  rows = [line for line in text.splitlines() if line.startswith("| hopper-random |")]
  mark = " ↓" if best.mean() < 84 - 40 else " ↑" if best.mean() > 84 + 40 else ""
  assert rows == [f"| hopper-random | {ours} (2/2){mark} | 84±40 |",  # Table 1, the paper's beside
                  f"| hopper-random | {both} |",  # its curves' numbers
                  f"| hopper-random | {both} | no runs (0/2) |"]  # the figure: gcql reused
  job, = planner.plan(campaign_spec.load_campaign(str(figure)), root, 30, MODEL)
  assert (job.column, job.seed, job.num_seeds) == ("gcql_p0.3", 0, 2)
  assert job.estimate_s == pytest.approx(1 + 150 * 2 / 16)  # 19.75 s
  assert f"| 1 | hopper_random / gcql_p0.3 / s0-1 | 2 | {job.estimate_s / 60:.1f} | table |" in (
      text.splitlines())
  assert "Next job: `python -m experiments.campaign run --campaign=tiny_fig " in text
  assert [(e.count("done"), e.count("pending"), e.reused) for e in entries] == [(2, 0, 0),
                                                                               (0, 2, 2)]
  got = json.load(open(f"{out}/paper.json"))
  assert got["queue"][1]["jobs"][0]["estimate_s"] == pytest.approx(job.estimate_s)
  cell = got["experiments"]["tiny_table"]["cells"][0]
  assert cell["max"] == pytest.approx([summary["max_normalized_score"]["mean"],
                                       summary["max_normalized_score"]["std"]])

  run(figure)
  entries, text = render()
  summary = json.load(open(f"{root}/tiny_fig/hopper_random/gcql_p0.3/s0-1/summary.json"))
  records = [json.loads(line) for line in
             open(f"{root}/tiny_fig/hopper_random/gcql_p0.3/s0-1/metrics.jsonl")]
  scores = np.array([r["normalized_score"] for r in records])
  assert np.allclose(scores.max(0), summary["max_normalized_score"]["per_seed"])
  fig_cells = cells.campaign_cells(campaign_spec.load_campaign(str(figure)), root)
  np.testing.assert_allclose(fig_cells[("hopper_random", "gcql_p0.3")].curve_array(), scores)
  best = np.array(summary["max_normalized_score"]["per_seed"])
  final = np.array(summary["final_normalized_score"]["per_seed"])
  assert (f"| hopper-random | {both} | max {best.mean():.1f} ± {best.std():.1f}, final "
          f"{final.mean():.1f} ± {final.std():.1f} (2/2) |") in text.splitlines()
  assert "Next job: none, every cell is done." in text and all(not e.jobs for e in entries)
  if os.path.isfile(f"{out}/tiny_fig.png"):
    assert os.path.getsize(f"{out}/tiny_fig.png") > 0


def test_next_prints_the_campaign_a_lease_runs(tmp_path):
  """table1_random first; once its 45 cells are done (finished run directories), table1 (the
  command once, then the queue it reads in this process)."""
  root = tmp_path / "results"
  out = subprocess.run([sys.executable, "-m", "experiments.paper", "next",
                        f"--results_root={root}"], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
  assert (out.returncode, out.stdout) == (0, "table1_random\n"), out.stderr
  for task in ("hopper_random", "walker2d_random", "halfcheetah_random"):
    for algo in ("gcql", "cql", "redq"):
      run = root / "table1_random" / task / algo / "s0-4"
      run.mkdir(parents=True)
      (run / "config.json").write_text(json.dumps({"config": {
          "seed": 0, "num_seeds": 5, "schedule": {"online_steps": 90_000, "t_online": 1000}}}))
      (run / "summary.json").write_text("{}")
  first = queue.next_job(queue.lazy(layout.QUEUE, str(root), 20 * 60, paper_model()))
  assert first[0].campaign.name == "table1"


def test_a_bad_bench_table_is_one_line(tmp_path):
  """--bench that is no bench table: the campaign tool's one line, said once."""
  bench = tmp_path / "bench.json"
  bench.write_text('{"runs": 5}')
  out = subprocess.run([sys.executable, "-m", "experiments.paper", "next", f"--bench={bench}"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
  assert out.returncode == 1 and out.stdout == ""
  assert out.stderr.splitlines() == [
      f"CampaignError: cannot read the throughput table --bench={bench} (TypeError: 'int' object "
      "is not iterable); pass an experiments.bench output, or --bench='' for the fallback"]
