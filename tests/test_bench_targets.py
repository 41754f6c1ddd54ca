"""make bench's summary of targets (bench/targets.py): what the scripts report is what it prints."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _targets(monkeypatch, tmp_path):
    spec = importlib.util.spec_from_file_location("bench_targets", ROOT / "bench" / "targets.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "TARGETS_FILE", tmp_path / "build" / "bench" / "targets.jsonl")
    monkeypatch.setattr(module, "ROOT", tmp_path)
    return module


def test_every_reported_target_is_kept_and_summarised_with_its_verdict(monkeypatch, tmp_path, capsys):
    targets = _targets(monkeypatch, tmp_path)
    assert targets.main() == 1 and "run `make bench`" in capsys.readouterr().out  # nothing measured yet
    targets.report("30", "myocal fit end to end", "<= 1.5 s wall", "3.25 s", False)
    targets.report("12", "C equilibrium", "<= 0.3 us/point", "0.1 us/point", True)
    rows = [json.loads(line) for line in targets.TARGETS_FILE.read_text().splitlines()]
    assert [(r["issue"], r["met"]) for r in rows] == [("30", False), ("12", True)]
    capsys.readouterr()
    assert targets.main() == 0
    out = capsys.readouterr().out
    assert "1 of 2 met" in out
    assert any(line.lstrip().startswith("NOT met") and "myocal fit end to end" in line and "3.25 s" in line
               for line in out.splitlines())
