"""The benchmark recipe end to end on its smoke preset: demos, imitation (with the world
model adapted first for MemoryVLA++), the SB3 reference, evaluation on held-out seeds,
the results JSON in the documented schema, the table and the chart; a rerun keeps rows."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil

import pytest

from tests.recipe_runner import ROOT, run_recipe

spec = importlib.util.spec_from_file_location("benchmark", ROOT / "recipes/benchmark.py")
benchmark = importlib.util.module_from_spec(spec)
spec.loader.exec_module(benchmark)


def test_benchmark_smoke_preset_writes_the_documented_results_and_resumes(tmp_path):
    args = ["preset=smoke", f"runs_dir={tmp_path}/runs", f"results_dir={tmp_path}/results"]
    first = run_recipe("benchmark.py", args)
    results = json.loads((tmp_path / "results/benchmark_main.json").read_text())
    assert results["preset"] == "smoke" and len(results["commit"]) >= 7
    assert results["demo_episodes"] == 3  # the table's, not the preset's 5
    card = json.loads((tmp_path / "runs/smoke/demos_main_32px_ShellGameTouch-v1/card.json").read_text())
    assert len(card["episodes"]) == 3
    assert set(results["methods"]) == {"reactive", "memoryvla_pp", "memoryvla_pp_one_entry", "sb3_ppo"}
    # the counterfactual: memoryvla_pp's tested checkpoint and execution with a one-entry FIFO bank
    one = results["methods"].pop("memoryvla_pp_one_entry")
    pp_execution = results["methods"]["memoryvla_pp"]["execution"]
    assert one["train_minutes"] == 0.0 and one["source"]["execution"] == pp_execution
    assert one["execution"]["checkpoints"] == [pp_execution["checkpoint"]]
    assert one["execution"]["chosen"] == pp_execution["chosen"] | {
        "memory": {"length": 1, "consolidation": "fifo"}
    }
    assert one["tasks"]["ShellGameTouch"]["episodes"] == 2
    assert re.search(r"^memoryvla_pp_one_entry\s+ShellGameTouch\s+success", first, re.M)
    for name, row in results["methods"].items():
        assert row["train_minutes"] > 0, name
        r = row["tasks"]["ShellGameTouch"]
        assert r["episodes"] == 2 and 0 <= r["ci95"][0] <= r["success"] <= r["ci95"][1] <= 1, name
        assert 0 <= r["score"] <= 100, name
    for name in ("reactive", "memoryvla_pp"):  # the execution chosen on validation seeds, then tested
        execution = results["methods"][name]["execution"]
        assert execution["candidates"] == [{}, {"execution": {"ensemble_chunks": 1}}], name
        assert execution["checkpoints"] == ["best", "final"] and execution["episodes"] == 2, name
        rates = execution["validation"]["final"]  # no validation in training here: final/ alone
        assert list(execution["validation"]) == ["final"] and execution["checkpoint"] == "final", name
        assert execution["chosen"] == execution["candidates"][rates.index(max(rates))], name
        assert re.search(
            rf"^{name}\s+tested final/, .*\(validation final/ as trained .* / final/ ensemble_chunks=1 ",
            first,
            re.M,
        )
    assert "execution" not in results["methods"]["sb3_ppo"]
    assert results["methods"]["memoryvla_pp"]["world_model_minutes"] > 0  # part of its budget
    assert "world_model_minutes" not in results["methods"]["reactive"]
    pp = results["methods"]["memoryvla_pp"]["recipe"]
    assert pp["world_model"].endswith("main/world_model/checkpoint.pt")
    assert (tmp_path / "runs/smoke/main/world_model/metrics.json").exists()
    assert "world model: PSNR" in first
    table = (tmp_path / "results/benchmark_main.md").read_text()
    assert table.count("\n") >= 4 and "memoryvla_pp" in table
    assert table.startswith("| method | ShellGameTouch | average | train min | tested |")
    assert re.search(r"^\| sb3_ppo \|.* \| — \|$", table, re.M)
    wm = results["methods"]["memoryvla_pp"]
    total = wm["world_model_minutes"] + wm["train_minutes"]
    assert f"| {total:.1f} ‡ ({wm['world_model_minutes']:.1f} + {wm['train_minutes']:.1f}) ×2 |" in table
    # the preset's two rows at a time, each in a worker process; SB3 alone after them
    assert results["methods"]["reactive"]["jobs"] == 2 and "jobs" not in results["methods"]["sb3_ppo"]
    assert "×N: trained with up to N rows at a time" in table
    assert re.search(r"^\| reactive \|.* \| \d+\.\d ×2 \|", table, re.M)
    assert (tmp_path / "results/benchmark_main.png").stat().st_size > 0
    again = run_recipe("benchmark.py", args)
    assert all(f"{name}: kept from" in again for name in [*results["methods"], "memoryvla_pp_one_entry"])
    # a table on the main table's demos: its row of the same recipe is that run, not retrained
    shared = run_recipe("benchmark.py", args + ["table=ablations"])
    assert "reactive: kept from table main's run" in shared and "fusion_add: kept" not in shared
    ablations = json.loads((tmp_path / "results/benchmark_ablations.json").read_text())["methods"]
    assert ablations["reactive"] == results["methods"]["reactive"] | {"from_table": "main"}
    assert ablations["fusion_add"]["recipe"]["overrides"]["memory"] == {"fusion": "add"}
    assert not (tmp_path / "runs/smoke/demos_ablations_32px_ShellGameTouch-v1").exists()
    assert "| reactive (table main's run) |" in (tmp_path / "results/benchmark_ablations.md").read_text()
    # a table grouped by seed: its seed-0 row is table main's run, its seed-1 row trained here
    seeded = run_recipe("benchmark.py", args + ["table=joint"])
    assert "reactive: kept from table main's run" in seeded
    view = json.loads((tmp_path / "results/benchmark_seeds.json").read_text())
    assert view["tasks"] == ["ShellGameTouch"] and list(view["methods"]) == ["reactive"]
    seeds = view["methods"]["reactive"]["seeds"]
    assert sorted(seeds) == ["0", "1"]
    assert seeds["0"]["tasks"]["ShellGameTouch"] == {
        k: results["methods"]["reactive"]["tasks"]["ShellGameTouch"][k]
        for k in ("success", "ci95", "episodes")
    }
    assert seeds["1"]["train_minutes"] > 0 and seeds["1"]["tasks"]["ShellGameTouch"]["episodes"] == 2
    assert "| reactive | " in (tmp_path / "results/benchmark_seeds.md").read_text()
    # that table's row tested again there: the copy follows it
    main_json = tmp_path / "results/benchmark_main.json"
    original = main_json.read_text()
    retested = json.loads(original)
    retested["methods"]["reactive"]["tasks"]["ShellGameTouch"]["score"] = 42.0
    main_json.write_text(json.dumps(retested))
    run_recipe("benchmark.py", args + ["table=ablations"])
    ablations = json.loads((tmp_path / "results/benchmark_ablations.json").read_text())["methods"]
    assert ablations["reactive"] == retested["methods"]["reactive"] | {"from_table": "main"}
    main_json.write_text(original)
    # a changed recipe with only=[reactive] (through the table's own train settings): that row
    # retrains, the other stale row is marked
    changed = args + ["+presets.smoke.tables.main.train.lr=1e-3", "only=[reactive]"]
    third = run_recipe("benchmark.py", changed)
    assert "reactive: kept from" not in third and "memoryvla_pp: kept from" not in third
    assert "reactive: its checkpoint was trained with another recipe" in third
    assert (tmp_path / "runs/smoke/main/reactive.superseded/checkpoint.pt").exists()
    table = (tmp_path / "results/benchmark_main.md").read_text()
    assert "| memoryvla_pp † |" in table and "| reactive |" in table and "| sb3_ppo |" in table
    assert "`only=[memoryvla_pp]` retrains it" in table
    redone = json.loads((tmp_path / "results/benchmark_main.json").read_text())["methods"]
    assert redone["reactive"]["recipe"]["lr"] == 1e-3
    assert redone["reactive"]["jobs"] == 1  # trained alone, in the benchmark's process
    assert redone["memoryvla_pp"] == results["methods"]["memoryvla_pp"]
    # a run that trains nothing keeps the commit its rows were trained at; rerun=true retrains.
    # The preset's lr of 1e-3 is the same recipe as the table's above: the row is kept
    path = tmp_path / "results/benchmark_main.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"commit": "0000000"}))
    kept = args + ["presets.smoke.train.lr=1e-3", "only=[reactive]"]
    assert "reactive: kept from" in run_recipe("benchmark.py", kept)
    assert json.loads(path.read_text())["commit"] == "0000000"
    rerun = run_recipe("benchmark.py", kept + ["rerun=true"])  # the same recipe, trained again
    assert "reactive: kept from" not in rerun and "reactive: rerun=true, moved to" in rerun
    assert re.search(r"^reactive\s+ShellGameTouch\s+success", rerun, re.M)  # evaluated again
    assert json.loads(path.read_text())["commit"] == results["commit"]
    # a rerun whose run has not reached its steps resumes it (a stopped rerun continues)
    longer = run_recipe("benchmark.py", kept + ["rerun=true", "presets.smoke.train.steps=4"])
    assert "moved to" not in longer
    assert json.loads(path.read_text())["methods"]["reactive"]["steps"] == 4
    # rows trained on another demo count are not kept
    path.write_text(json.dumps(json.loads(path.read_text()) | {"demo_episodes": 99}))
    recount = run_recipe("benchmark.py", kept)
    assert "its rows were trained on 99 demos per task, not 3" in recount
    assert set(json.loads(path.read_text())["methods"]) == {"reactive"}
    # nor rows of another version of a task (the file's versions are not the suite's)
    path.write_text(json.dumps(json.loads(path.read_text()) | {"task_versions": {"ShellGameTouch": 7}}))
    reversion = run_recipe("benchmark.py", kept)
    assert "its rows are of other task versions ({'ShellGameTouch': 7}): not kept" in reversion
    assert json.loads(path.read_text())["task_versions"] == {"ShellGameTouch": 1}  # the suite's
    # another execution choice (more validation episodes) evaluates the trained run again, untrained
    before = json.loads(path.read_text())["methods"]["reactive"]
    chosen = run_recipe("benchmark.py", kept + ["presets.smoke.select_episodes=4"])
    assert "reactive: trained as kept" in chosen and "evaluated again with the preset's execution" in chosen
    after = json.loads(path.read_text())["methods"]["reactive"]
    assert after["execution"]["episodes"] == 4 and len(after["execution"]["validation"]["final"]) == 2
    assert {k: after[k] for k in ("train_minutes", "steps", "recipe")} == {
        k: before[k] for k in ("train_minutes", "steps", "recipe")
    }
    # a run that is gone is not trained again to choose its execution: the row is kept, marked §
    shutil.rmtree(tmp_path / "runs/smoke/main/reactive")
    gone = run_recipe("benchmark.py", kept + ["presets.smoke.select_episodes=6"])
    assert (
        "reactive: kept; its run" in gone
        and "is gone" in gone
        and not re.search(r"^reactive\s+\S+\s+success", gone, re.M)
    )
    assert json.loads(path.read_text())["methods"]["reactive"] == after
    assert re.search(
        r"^\| reactive \|.* \| final/, (as trained|ensemble_chunks=1) § \|$",
        (tmp_path / "results/benchmark_main.md").read_text(),
        re.M,
    )


def test_benchmark_only_names_unknown_methods(tmp_path):
    args = ["preset=smoke", f"runs_dir={tmp_path}/runs", f"results_dir={tmp_path}/results"]
    out = run_recipe("benchmark.py", args + ["only=[reactiv]"], check=False)
    assert "only=['reactiv']: not methods of table 'main'" in out


def test_a_tables_own_settings_replace_the_presets_for_its_rows_only():
    from omegaconf import OmegaConf

    preset = OmegaConf.create(
        {
            "executions": [{}],
            "checkpoints": ["best", "final"],
            "select_episodes": 50,
            "train": {"steps": 10, "lr": 1e-3, "overrides": {"action": {"chunk": 8}}},
            "tables": {
                "main": {
                    "tasks": ["A"],
                    "train": {"lr": 5e-4, "overrides": {"cognition": {"prompt": "{instruction}"}}},
                    "checkpoints": ["best"],
                },
                "other": {"tasks": ["A"]},
            },
        }
    )
    OmegaConf.set_struct(preset, True)  # as Hydra gives it: a new key in a merge would be refused
    main = benchmark.preset_for(preset, "main")
    assert OmegaConf.to_container(main.train) == {
        "steps": 10,
        "lr": 5e-4,
        "overrides": {"action": {"chunk": 8}, "cognition": {"prompt": "{instruction}"}},
    }
    assert benchmark.execution_choice(main) == {"candidates": [{}], "checkpoints": ["best"], "episodes": 0}
    assert benchmark.recipe_of({"policy": "reactive"}, OmegaConf.to_container(main.train), "wm")[
        "overrides"
    ] == {"action": {"chunk": 8}, "cognition": {"prompt": "{instruction}"}}
    other = benchmark.preset_for(preset, "other")
    assert other.train == preset.train
    assert benchmark.execution_choice(other)["checkpoints"] == ["best", "final"]
    assert benchmark.execution_choice(other)["episodes"] == 50
    assert preset.train.lr == 1e-3 and preset.checkpoints == ["best", "final"]  # not changed in place


def test_markdown_names_the_tested_checkpoint_and_execution_and_marks_a_row_tested_otherwise():
    k1 = {"execution": {"ensemble_chunks": 1}}
    preset = {"candidates": [k1], "checkpoints": ["best", "final"], "episodes": 50}
    chose = {"chosen": k1}

    def row(execution):
        task = {"success": 0.5, "ci95": [0.25, 0.75], "episodes": 4, "score": 50.0}
        return {"train_minutes": 2.0, "tasks": {"A": task}, "execution": execution}

    methods = {
        "new": row(preset | {"validation": {"best": [0.4], "final": [0.5]}, "checkpoint": "final"} | chose),
        # before the checkpoint choice: the run's best, else final
        "before": row({"candidates": [k1], "episodes": 0, "validation": [], "chosen": k1}),
        "old": row({"candidates": [{}, k1], "episodes": 50, "chosen": {}}),
        "sb3_ppo": {"train_minutes": 1.0, "tasks": row({})["tasks"], "recipe": {"kind": "sb3_ppo"}},
    }
    table = benchmark.markdown({"methods": methods}, ["A"], selection=preset)
    assert table.startswith("| method | A | average | train min | tested |\n")
    assert "| new | 50 [25, 75] | 50.0 | 2.0 | final/, ensemble_chunks=1 |" in table
    assert "| before | 50 [25, 75] | 50.0 | 2.0 | ensemble_chunks=1 § |" in table
    assert "| old | 50 [25, 75] | 50.0 | 2.0 | as trained § |" in table  # chosen among others, before
    assert "| sb3_ppo | 50 [25, 75] | 50.0 | 1.0 | — |" in table
    footnote = table.split("\ntested: ")[1]
    assert footnote.startswith("how chunks become actions (the execution), the preset's for every row, `e")
    assert "; the checkpoint, of the run's `best/` and `final/` (`best/` kept during training" in footnote
    assert "on the first 50 validation seeds per task" in table and "`as trained`: the policy's own" in table
    assert "§ tested otherwise, before" in table
    only_new = benchmark.markdown({"methods": {"new": methods["new"]}}, ["A"], selection=preset)
    assert "as trained" not in only_new and "§" not in only_new
    as_trained = benchmark.markdown(
        {"methods": {"new": row({"candidates": [{}], "episodes": 0, "validation": [], "chosen": {}})}}, ["A"]
    )
    assert as_trained.startswith("| method | A | average | train min |\n") and "§" not in as_trained


def test_a_run_writes_outside_the_record_and_publish_copies_its_table_there(tmp_path):
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "recipes/configs/benchmark.yaml")
    assert cfg.results_dir == "outputs/benchmark" and cfg.publish is False  # never the record by default
    assert benchmark.RECORD == ROOT / "results"
    run = tmp_path / "outputs"
    run.mkdir()
    files = []
    for suffix, data in ((".json", b"{}"), (".md", b"| t |"), (".png", b"\x89PNG")):
        files.append(run / f"benchmark_x{suffix}")
        files[-1].write_bytes(data)
    record = tmp_path / "results"
    published = benchmark.publish(files, record)
    assert [p.name for p in published] == ["benchmark_x.json", "benchmark_x.md", "benchmark_x.png"]
    assert [p.read_bytes() for p in published] == [f.read_bytes() for f in files]
    assert sorted(p.name for p in record.iterdir()) == [
        "benchmark_x.json",
        "benchmark_x.md",
        "benchmark_x.png",
    ]


def _row(seed: int | None, tasks: dict[str, float]) -> dict:
    recipe = {"policy": "reactive"} | ({} if seed is None else {"seed": seed})
    cells = {
        t: {"success": s, "ci95": [max(0.0, s - 0.1), min(1.0, s + 0.1)], "episodes": 100}
        for t, s in tasks.items()
    }
    return {"recipe": recipe, "train_minutes": 1.0, "tasks": cells}


def test_the_seed_view_takes_its_controls_from_another_tables_results(tmp_path):
    dynamic = {
        "commit": "abc",
        "methods": {
            "memoryvla": _row(None, {"A": 0.3, "B": 0.1}),
            "memoryvla_seed1": _row(1, {"A": 0.5, "B": 0.3}),
        },
    }
    view = benchmark.by_seed(dynamic, ["A", "B"])
    static = {
        "commit": "def",
        "methods": {
            "reactive_grounded": _row(None, {"P": 0.2}),
            "reactive_grounded_seed1": _row(1, {"P": 0.4}),
            "other": _row(None, {"P": 0.9}),
        },
    }
    (tmp_path / "benchmark_static.json").write_text(json.dumps(static))
    missing = tmp_path / "nowhere"
    view = benchmark.with_controls(
        view, {"static": ["reactive_grounded", "reactive_grounded_seed1"]}, [missing, tmp_path]
    )
    assert view["tasks"] == ["A", "B", "P"]
    assert set(view["methods"]) == {"memoryvla", "reactive_grounded"}  # "other" was not asked for
    assert view["methods"]["reactive_grounded"]["seeds"]["1"]["tasks"]["P"]["success"] == 0.4
    table = benchmark.seed_markdown(view)
    assert "| memoryvla | 30 / 50 (mean 40.0) | 10 / 30 (mean 20.0) | — | 30.0 |" in table
    assert "| reactive_grounded | — | — | 20 / 40 (mean 30.0) | 30.0 |" in table
    with pytest.raises(KeyError, match="no rows"):
        benchmark.with_controls(benchmark.by_seed(dynamic, ["A", "B"]), {"static": ["reactive"]}, [tmp_path])
    with pytest.raises(FileNotFoundError, match="table=ghost"):
        benchmark.with_controls(benchmark.by_seed(dynamic, ["A", "B"]), {"ghost": ["x"]}, [tmp_path])


def test_no_tables_seed_view_shares_its_results_file():
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "recipes/configs/benchmark.yaml")
    for preset in cfg.presets.values():
        for name, table in preset.tables.items():
            assert table.get("by_seed") != name, name  # the view would overwrite benchmark_<name>.json
