"""Results come home intact (issue 32, the results path): collect honours a live run's workdir
lock, writes each run whole or not at all (a full disk, a retry), refuses an archive's damaged
run; a run of another config than the campaign plans is stale; the page names a damaged run and
leaves it out; campaign files, flags, --out and --results_root mistakes are one line each. Run
directories are written by hand: nothing trains."""
import errno
import json
import os
import shutil

import pytest

from adaptive_q import config as config_lib
from adaptive_q import records
from experiments.campaign import archive as campaign_archive
from experiments.campaign import grid
from experiments.campaign import plan as planner
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.paper import cells as cells_lib
from experiments.paper import layout, page, queue
from tests import in_process
from tests.test_campaign_inputs import fake_run, tree  # a run directory; a folder's file hashes

TINY = dict(hidden_dims=[32, 32], batch_size=32, t_initial=50, t_online=100, t_offline=50,
            online_steps=200, updates_per_call=50, eval_episodes=1, online_capacity=200,
            t_start=50, env_backend="gymnasium")
RATES = ["--bench=", "--updates_per_s=gcql:1=10", "--startup_s=1", "--efficiency=1",
         "--dataset_s=0"]
MODEL = timing.TimeModel({("gcql", "float32"): {1: 10.0}}, 1.0, 1.0, 0.0)
RUN = "hopper_random/gcql/s0"
cli = in_process.campaign


def write_campaign(path, seeds=1, **extra):
  """A campaign file `path` (its name is the campaign's): hopper_random x gcql, quick profile,
  TINY overrides, no dataset files; `extra` keys added or replaced."""
  config = {**dict(tasks=["hopper_random"], algos=["gcql"], seeds=seeds, profile="quick",
                   overrides=TINY), **extra}
  path.write_text(f"def get_config():\n  return {config!r}\n")
  return str(path)


def real_run(path, config, best):
  """A finished run directory of `config` (a Config of one seed) whose max normalized score is
  `best`: config.json as the runner writes it, three records, summary.json from them."""
  os.makedirs(path)
  with open(f"{path}/config.json", "w") as f:
    json.dump({"config": config_lib.to_dict(config), "profile": "quick"}, f)
  rows = [{"iteration": i, "env_steps": 100 * i, "updates": 50 * (i + 1), "wall_time": float(i),
           "eval_return": [float(i)], "normalized_score": [best - 2 + i]} for i in range(3)]
  with open(f"{path}/metrics.jsonl", "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)
  with open(f"{path}/summary.json", "w") as f:
    json.dump(records.summarize(rows), f)


def one_line(out) -> str:
  """The single stderr line of a refused command (exit status 1, no traceback)."""
  lines = out.stderr.strip().splitlines()
  assert out.returncode == 1 and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
  return lines[0]


def archived(tmp_path, records=3, done=True, name="tiny.tgz"):
  """An archive (pack on the "device") of campaign tiny's run hopper_random/gcql/s0."""
  device = tmp_path / "device" / "tiny"
  shutil.rmtree(device, ignore_errors=True)
  fake_run(f"{device}/{RUN}", records=records, done=done)
  campaign_archive.pack(str(device), str(tmp_path / name))
  return str(tmp_path / name)


def test_collect_skips_a_run_that_a_live_run_holds(tmp_path):
  """E1: the run directory here is locked by a live experiments.run (records.RunRecords.lock):
  collect copies nothing of it, names the pid, exit 1; once the lock is gone, it is updated."""
  archive, here = archived(tmp_path), tmp_path / "here"
  dest = f"{here}/tiny/{RUN}"
  fake_run(dest, records=1)
  with records.RunRecords(dest).lock():
    before = tree(here)
    out = cli("collect", f"--archive={archive}", f"--results_root={here}")
    assert out.returncode == 1, out.stdout + out.stderr
    assert out.stdout.strip() == (f"busy: {RUN} is in use by a run here (pid {os.getpid()}); "
                                  "nothing of it was copied (collect again once that run ends)")
    assert tree(here) == before
  out = cli("collect", f"--archive={archive}", f"--results_root={here}")
  assert (out.returncode, out.stdout.strip()) == (0, f"updated: {RUN}")
  summary = f"tiny/{RUN}/summary.json"
  assert tree(here)[summary] == tree(tmp_path / "device")[summary]
  assert not os.path.exists(f"{dest}/checkpoints") and not os.path.exists(f"{dest}/.lock")


def test_collect_on_a_full_disk_leaves_the_run_as_it_was_and_a_retry_finishes(tmp_path,
                                                                               monkeypatch):
  """E2: the disk fills while summary.json is copied: one line naming the file, the unfinished
  run here byte-identical, nothing staged left behind; the retry with room takes the archive's
  run whole. An empty summary.json (a full disk's) is no finished run: damaged, and collect
  replaces it."""
  archive, here = archived(tmp_path), tmp_path / "here"
  dest = f"{here}/tiny/{RUN}"
  fake_run(dest, records=1)
  before = tree(here)
  copy = shutil.copyfile

  def full(src, dst, **kw):
    if dst.endswith("summary.json"):
      raise OSError(errno.ENOSPC, "No space left on device", dst)
    return copy(src, dst, **kw)

  monkeypatch.setattr(shutil, "copyfile", full)
  line = one_line(cli("collect", f"--archive={archive}", f"--results_root={here}"))
  assert line.startswith("CampaignError: collect: cannot write ") and line.endswith(
      "summary.json (No space left on device); each run is as it was or as the archive has it "
      "(0 collected): make room (or fix the folder) and collect again to finish"), line
  assert tree(here) == before and sorted(os.listdir(f"{here}/tiny")) == ["hopper_random"]
  monkeypatch.setattr(shutil, "copyfile", copy)
  out = cli("collect", f"--archive={archive}", f"--results_root={here}")
  assert (out.returncode, out.stdout.strip()) == (0, f"updated: {RUN}")
  device = tree(tmp_path / "device" / "tiny")
  assert {k: v for k, v in tree(f"{here}/tiny").items() if k.startswith(RUN)} == device

  open(f"{dest}/summary.json", "w").close()  # torn at the disk's end: empty
  campaign = campaign_spec.load_campaign(write_campaign(tmp_path / "tiny.py"))
  assert grid.cell_states(campaign, str(here)) == {("hopper_random", "gcql", 0): "damaged"}
  assert f"damaged: {dest}/summary.json cannot be read (JSONDecodeError: " in grid.status_text(
      campaign, str(here))
  out = cli("collect", f"--archive={archive}", f"--results_root={here}")
  assert (out.returncode, out.stdout.strip()) == (0, f"updated: {RUN}")
  assert grid.cell_states(campaign, str(here)) == {("hopper_random", "gcql", 0): "done"}


def test_collect_puts_back_what_a_killed_collect_moved_away(tmp_path):
  """E2: a collect killed between its two renames left the run here in .collect-<pid>/old/
  (that pid gone): the next collect renames it back before it compares: replaced by the
  archive's unfinished run of 2 records (1 here), or kept as it was (5 here)."""
  archive = archived(tmp_path, records=2, done=False)
  dead = 2 ** 22 + 1  # above Linux's largest pid: no such process
  for records_here, outcome in ((1, "updated"), (5, "kept")):
    here = tmp_path / f"here{records_here}"
    moved = f"{here}/tiny/.collect-{dead}/old/{RUN}"
    fake_run(moved, records=records_here)
    fake_run(f"{here}/tiny/.collect-{dead}/new/{RUN}", records=3, done=True)
    before = tree(moved)
    assert campaign_archive.collect(archive, str(here))[outcome] == [RUN]
    assert ".collect-" not in " ".join(os.listdir(f"{here}/tiny"))
    after = tree(f"{here}/tiny/{RUN}")
    assert (after == before) == (outcome == "kept")
    assert (after == tree(tmp_path / "device" / "tiny" / RUN)) == (outcome == "updated")


def test_a_run_of_another_config_is_stale(tmp_path, capsys):
  """E3: a finished run whose config.json differs from the campaign's plan (online_prob 0.3, the
  quick profile's t_online) counts nowhere: status lists it with the differing flags, the cell
  is planned (into that folder, so `run` refuses in one line), the page does not count it. The
  same run with the campaign's config is done and counted; so is the one of another profile
  not."""
  spec = write_campaign(tmp_path / "tiny.py")
  campaign, root = campaign_spec.load_campaign(spec), str(tmp_path / "results")
  path = f"{root}/tiny/{RUN}"
  planned = campaign.config("hopper_random", "gcql")
  other = {k: v for k, v in TINY.items() if k in config_lib.CONFIG_FLAGS}
  real_run(path, config_lib.make_config("hopper_random", "gcql", "quick", overrides=(
      config_lib.flag_overrides({**other, "online_prob": 0.3, "t_online": 200}))), 50.0)
  assert grid.cell_states(campaign, root) == {("hopper_random", "gcql", 0): "pending"}
  lines = grid.status_text(campaign, root).splitlines()
  assert lines[2].split() == ["hopper_random", "gcql", "stale"]
  assert lines[3] == (f"stale: {path} ran another config than the campaign plans (online_prob, "
                      "t_online differ). Its cells are not counted and are planned again "
                      "into that folder: move it away (or restore the campaign's config)")
  job, = planner.plan(campaign, root, 60, MODEL)
  assert job.workdir == path and not job.resume
  assert lines[3] in planner.describe(campaign, root, [job], MODEL, 60).splitlines()
  assert one_line(cli("run", f"--campaign={spec}", f"--results_root={root}", *RATES)) == (
      f"CampaignError: {lines[3]}; nothing was run")
  cell = cells_lib.campaign_cells(campaign, root)[("hopper_random", "gcql")]
  assert (cell.done, cell.max_scores) == ([], [])
  exp = layout.Experiment("tiny", "Figure 6", spec, "tiny", layout.LABELS)
  text = page.render([exp], queue.build([spec], root, 60, MODEL), root, str(tmp_path / "page"),
                     1, MODEL)
  assert "| hopper-random | no runs (0/1) |" in text
  assert capsys.readouterr().err.splitlines() == [lines[3]]

  shutil.rmtree(path)
  real_run(path, planned, 50.0)
  assert grid.cell_states(campaign, root) == {("hopper_random", "gcql", 0): "done"}
  assert planner.plan(campaign, root, 60, MODEL) == []
  cell = cells_lib.campaign_cells(campaign, root)[("hopper_random", "gcql")]
  assert (cell.done, cell.max_scores) == ([0], [50.0])
  info = json.load(open(f"{path}/config.json"))
  json.dump({**info, "profile": "paper"}, open(f"{path}/config.json", "w"))
  assert [r.stale for r in grid.stale_runs(campaign, root)] == [("profile",)]


def test_collect_refuses_a_damaged_run_of_the_archive_by_name(tmp_path):
  """E7: the archive's run with a torn config.json (or summary.json) is not collected, named,
  exit 1; the archive's other run is."""
  device, here = tmp_path / "device" / "tiny", tmp_path / "here"
  fake_run(f"{device}/{RUN}", records=3, done=True)
  fake_run(f"{device}/hopper_random/gcql/s1", records=3, done=True)
  for name in ("config.json", "summary.json"):
    with open(f"{device}/{RUN}/{name}", "r+") as f:
      f.truncate(12)
    archive = str(tmp_path / f"{name}.tgz")
    campaign_archive.pack(str(device), archive)
    shutil.rmtree(here, ignore_errors=True)
    out = cli("collect", f"--archive={archive}", f"--results_root={here}")
    assert out.returncode == 1, out.stdout + out.stderr
    added, damaged = out.stdout.strip().splitlines()
    assert added == "added: hopper_random/gcql/s1"
    assert damaged.startswith(f"damaged: {RUN} in the archive: its {name} cannot be read "
                              "(JSONDecodeError: ") and damaged.endswith(
        "; it was not collected (pack it again on the device)")
    assert not os.path.exists(f"{here}/tiny/{RUN}")
    fake_run(f"{device}/{RUN}", records=3, done=True)


def test_the_page_names_a_damaged_run_and_leaves_it_out(tmp_path, capsys):
  """E5: of four one-seed runs of a cell, one is intact; the others have a torn summary.json, a
  torn last metrics line, a short per_seed. Each is named in one line on stderr and left out;
  the cell holds the intact run's number."""
  spec = write_campaign(tmp_path / "tiny.py", seeds=[0, 1, 2, 3])
  campaign, root = campaign_spec.load_campaign(spec), str(tmp_path / "results")
  base = f"{root}/tiny/hopper_random/gcql"
  for seed in range(4):
    real_run(f"{base}/s{seed}", campaign.config("hopper_random", "gcql", seed), 40.0 + seed)
  with open(f"{base}/s1/summary.json", "r+") as f:
    f.truncate(20)
  with open(f"{base}/s2/metrics.jsonl", "r+") as f:
    f.truncate(os.path.getsize(f"{base}/s2/metrics.jsonl") - 9)
  summary = json.load(open(f"{base}/s3/summary.json"))
  summary["max_normalized_score"]["per_seed"] = []
  json.dump(summary, open(f"{base}/s3/summary.json", "w"))
  exp = layout.Experiment("tiny", "Figure 6", spec, "tiny", layout.LABELS)
  entries = queue.build([spec], root, 60, MODEL)
  text = page.render([exp], entries, root, str(tmp_path / "paper"), 1, MODEL)
  assert "| hopper-random | max 40.0 ± 0.0, final 40.0 ± 0.0 (1/4, 3 damaged) |" in text
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 3, lines
  for line, (seed, file) in zip(lines, [(1, "summary.json"), (2, "metrics.jsonl"),
                                        (3, "summary.json")]):
    assert line.startswith(f"damaged: {base}/s{seed}/{file} cannot be read (") and line.endswith(
        "); left out of hopper_random gcql"), line
  assert "per_seed holds 0 scores for 1 seeds" in lines[2]


def test_paper_refuses_a_missing_root_and_an_out_that_is_no_folder(tmp_path, capsys,
                                                                    monkeypatch):
  """E18 and E5's --out: rendering from a --results_root that does not exist, or into an --out
  that is a file or read-only: one line, exit 1, nothing written; `next` takes a fresh empty
  root; `next --budget_min=nan` is one line."""
  paper = lambda *args: in_process.main("paper.__main__", *args)
  missing, out = tmp_path / "typo", tmp_path / "page"
  assert paper(f"--results_root={missing}", f"--out={out}") == 1
  assert capsys.readouterr().err.splitlines() == [
      f"CampaignError: --results_root={missing} does not exist: the page would show no runs; "
      "pass the folder the campaign folders are in"]
  assert not os.path.exists(out) and not os.path.exists(missing)
  (tmp_path / "results").mkdir()
  (tmp_path / "file").write_text("x")
  assert paper(f"--results_root={tmp_path / 'results'}", f"--out={tmp_path / 'file'}") == 1
  err = capsys.readouterr().err.splitlines()
  assert len(err) == 1 and err[0].startswith(f"CampaignError: --out={tmp_path / 'file'} cannot "
                                             "hold the page (") and err[0].endswith(
      "); pass a folder that can be written"), err
  def read_only(**kw):  # as a read-only folder answers (the tests may run as root)
    raise PermissionError(errno.EACCES, "Permission denied", kw.get("dir"))

  monkeypatch.setattr(page.tempfile, "TemporaryFile", read_only)
  assert paper(f"--results_root={tmp_path / 'results'}", f"--out={out}") == 1
  assert capsys.readouterr().err.splitlines() == [
      f"CampaignError: --out={out} cannot hold the page (Permission denied); pass a folder that "
      "can be written"]
  monkeypatch.undo()
  assert paper("next", f"--results_root={missing}") == 0
  assert capsys.readouterr().out == "table1_random\n"
  assert paper("next", "--budget_min=nan") == 1
  assert capsys.readouterr().err.splitlines() == [
      "CampaignError: --budget_min=nan must be a finite number of minutes > 0"]


@pytest.mark.parametrize("extra,message", [
    (dict(tasks=["hopper_random", "hopper_random"]),
     "tasks lists 'hopper_random' more than once; give each once"),
    (dict(algos=["gcql", "redq", "gcql"]), "algos lists 'gcql' more than once; give each once"),
    (dict(seeds=2.5), "seeds=2.5 must be a count >= 1 or a list of distinct integers >= 0"),
    (dict(seeds=None), "seeds=None must be a count >= 1 or a list of distinct integers >= 0"),
    (dict(datasets={"hopper_random": 123}), "datasets: 'hopper_random': 123 must be the path of "
                                            "a D4RL HDF5 file or Minari folder (a string)"),
    (dict(overrides=dict(TINY, td3bc_alpha=2.5)),
     "overrides: td3bc_alpha is a knob of learner td3bc (algo td3bc|td3bc_gc), but column gcql "
     "runs learner gcql; drop it or change the algo"),
    (dict(variants={"p": dict(algo="gcql", overrides={"awac_lambda": 2.0})}),
     "variants: p: overrides: awac_lambda is a knob of learner awac (algo awac), but column p "
     "runs learner gcql; drop it or change the algo"),
])
def test_campaign_file_mistakes_are_one_line(tmp_path, extra, message):
  """E9, E10, E16: one CampaignError line naming the file (the flag for another learner's
  knob, as experiments.run does)."""
  spec = write_campaign(tmp_path / "bad.py", **extra)
  assert one_line(cli("plan", f"--campaign={spec}", *RATES)) == (
      f"CampaignError: {spec}: {message}")


def test_a_campaign_file_that_exits_at_import_is_one_line(tmp_path):
  """E10: sys.exit(0) at import (or in get_config) is the file's mistake, not exit status 0."""
  for name, text in (("imports", "import sys\nsys.exit(0)\n"),
                     ("gets", "import sys\ndef get_config():\n  sys.exit(3)\n")):
    spec = tmp_path / f"{name}.py"
    spec.write_text(text)
    where = "importing it" if name == "imports" else "get_config()"
    code = 0 if name == "imports" else 3
    assert one_line(cli("plan", f"--campaign={spec}", *RATES)).startswith(
        f"CampaignError: {spec}: {where} called sys.exit({code})")


@pytest.mark.parametrize("flag,message", [
    ("--budget_min=nan", "--budget_min=nan must be a finite number of minutes > 0"),
    ("--budget_min=inf", "--budget_min=inf must be a finite number of minutes > 0"),
    ("--minutes=nan", "--minutes=nan must be a finite number of minutes > 0 (or 0)"),
    ("--startup_s=nan", "--efficiency=1.0 must be in (0, 1], --startup_s=nan and --dataset_s=0.0 "
                        "finite and >= 0"),
    ("--dataset_s=nan", "--efficiency=1.0 must be in (0, 1], --startup_s=1.0 and --dataset_s=nan "
                        "finite and >= 0"),
    ("--updates_per_s=gcql:1=0", "--updates_per_s=gcql:1=0: S=1 must be >= 1 seeds and RATE=0 a "
                                 "finite number of updates/s > 0, e.g. gcql:5=2967"),
    ("--updates_per_s=gcql:1=-100", "RATE=-100 a finite number"),
    ("--updates_per_s=gcql:1=nan", "RATE=nan a finite number"),
    ("--updates_per_s=gcql:0=100", "S=0 must be >= 1 seeds"),
])
def test_time_flags_that_are_no_time_are_one_line(tmp_path, flag, message):
  """E11: nan, inf, a rate of 0 or below, a seed count of 0: refused before any plan."""
  spec = write_campaign(tmp_path / "tiny.py")
  line = one_line(cli("plan", f"--campaign={spec}", *RATES, flag))
  assert line.startswith("CampaignError: ") and message in line, line


def test_pack_out_a_folder_and_a_results_root_that_is_a_file(tmp_path):
  """E12: pack --out=<a folder>: one line, no <folder>.tmp left; collect, run, status with
  --results_root=<a file>: one line each."""
  spec = write_campaign(tmp_path / "tiny.py")
  root = tmp_path / "results"
  fake_run(f"{root}/tiny/{RUN}", records=3, done=True)
  (tmp_path / "out").mkdir()
  assert one_line(cli("pack", f"--campaign={spec}", f"--results_root={root}",
                      f"--out={tmp_path / 'out'}")) == (
      f"CampaignError: pack --out={tmp_path / 'out'} is a folder; pass the archive's file name, "
      f"e.g. --out={tmp_path / 'out' / 'tiny.tgz'}")
  assert sorted(os.listdir(tmp_path)) == ["out", "results", "tiny.py"]
  archive = archived(tmp_path)
  file = tmp_path / "file"
  file.write_text("x")
  refusal = (f"CampaignError: --results_root={file} is a file, not a folder; pass the folder the "
             "campaign folders go in")
  for args in (("collect", f"--archive={archive}"), ("run", f"--campaign={spec}", *RATES),
               ("status", f"--campaign={spec}")):
    assert one_line(cli(*args, f"--results_root={file}")) == refusal, args
  assert file.read_text() == "x"
