"""`khe-stage experiment`: runs, figures and the report, on a shortened schedule."""
import json
import subprocess
import sys

import yaml

from helpers import CONFIG


def test_experiment_writes_logs_figures_and_report(tmp_path):
    # A copy of the shipped configs with their keys in tmp_path; the attack scenarios beside them.
    for name in ("sim-dob-pid.yaml", "sim-pid.yaml", "attack-case1.yaml", "attack-case2.yaml"):
        doc = yaml.safe_load((CONFIG / name).read_text())
        if "keys" in doc:
            doc["keys"] = {k: str(tmp_path / "keys" / k) for k in ("public", "decryption", "homomorphic")} | {
                "enc_phi": str(tmp_path / "keys" / f"phi-{name}.json"), "bits": 120}
            doc["daemon"]["realtime"] = {}
            doc["controller_process"] = {"realtime": {}}
        (tmp_path / name).write_text(yaml.safe_dump(doc))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "experiment", "--config", str(tmp_path / "sim-dob-pid.yaml"),
                        "--out", str(out), "--only", "tracking_dob_pid,case1_detect", "--duration", "5.5"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "[1/2] tracking_dob_pid" in r.stderr and "[2/2] case1_detect" in r.stderr  # progress
    summaries = json.loads((out / "experiment.json").read_text())
    assert set(summaries) == {"tracking_dob_pid", "case1_detect"}
    assert summaries["tracking_dob_pid"]["detections"] == []
    dets = summaries["case1_detect"]["detections"]
    assert dets and 5.0 <= dets[0]["t"] <= 5.05 and all(d["component"] == [6, 1, 2] for d in dets)
    report = (out / "report.md").read_text()
    assert "| case1: components named | Ψ61^2 (eval) | Ψ61^2 |" in report
    for fig in ("fig_attacks.png", "fig_error_symbols.png"):
        assert (out / fig).read_bytes()[:4] == b"\x89PNG" and f"![{fig}]({fig})" in report
    assert (out / "case1_detect" / "log.csv").exists() and (out / "tracking_dob_pid" / "summary.json").exists()
