"""A real Prometheus scrapes a live simulated run; every dashboard expression must return data."""
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml

from helpers import write_config

REPO = Path(__file__).resolve().parents[1]
DASHBOARD = REPO / "tools/grafana/khe-stage-dashboard.json"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prometheus_binary():
    exe = shutil.which("prometheus")
    if exe is None and os.geteuid() == 0 and shutil.which("apt-get"):
        # The test setup installs Debian's prometheus package (CI runs as root).
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        r = subprocess.run(["apt-get", "install", "-y", "-q", "prometheus"], env=env, capture_output=True)
        if r.returncode != 0:
            subprocess.run(["apt-get", "update", "-q"], env=env, capture_output=True)
            subprocess.run(["apt-get", "install", "-y", "-q", "prometheus"], env=env, capture_output=True)
        exe = shutil.which("prometheus")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("Debian's prometheus package could not be installed")
        pytest.skip("prometheus is not installed (apt-get install prometheus)")
    return exe


def dashboard_expressions():
    dash = json.loads(DASHBOARD.read_text())
    return [(p["title"], t["expr"]) for p in dash["panels"] for t in p["targets"]]


def query(port, expr):
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=5) as r:
        doc = json.loads(r.read())
    assert doc["status"] == "success", doc
    return doc["data"]["result"]


def test_dashboard_json_is_provisionable():
    dash = json.loads(DASHBOARD.read_text())
    assert dash["uid"] and dash["panels"] and all(p["targets"] for p in dash["panels"])
    titles = " ".join(p["title"] for p in dash["panels"]).lower()
    for needed in ("position", "input", "tracking error", "cycle time", "latency", "deadline", "detection"):
        assert needed in titles
    for f in ("provisioning/datasources.yml", "provisioning/dashboards.yml", "prometheus.yml"):
        assert yaml.safe_load((REPO / "tools/grafana" / f).read_text())


def test_every_panel_expression_returns_data_from_a_live_run(tmp_path, keyset):
    prom = prometheus_binary()
    dport, cport, pport = free_port(), free_port(), free_port()
    cfg = write_config(tmp_path, keyset=keyset, metrics={"enabled": True, "daemon_port": dport, "controller_port": cport},
                       reference={"profile": "paper", "duration_s": 30.0})
    scenario = tmp_path / "attack.yaml"
    scenario.write_text("attack: {component: [6, 1, 2], lam: 12, t0_s: 2.0, t1_s: 4.0}\n")
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump({
        "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
        "scrape_configs": [{"job_name": "khe-stage-daemon", "static_configs": [{"targets": [f"127.0.0.1:{dport}"]}]},
                           {"job_name": "khe-stage-controller", "static_configs": [{"targets": [f"127.0.0.1:{cport}"]}]}]}))
    prom_proc = subprocess.Popen([prom, f"--config.file={tmp_path / 'prometheus.yml'}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                                  f"--web.listen-address=127.0.0.1:{pport}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run = subprocess.Popen([sys.executable, "-m", "khe_stage.tools.cli", "run", "--config", str(cfg), "--out", str(tmp_path / "out"),
                            "--attack", str(scenario)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    missing = {}
    try:
        time.sleep(10)
        exprs = [(t, e.replace("$__rate_interval", "10s")) for t, e in dashboard_expressions()]
        give_up = time.monotonic() + 15
        while time.monotonic() < give_up:
            missing = {}
            for title, e in exprs:
                try:
                    if not query(pport, e):
                        missing[title] = e
                except OSError as exc:
                    missing[title] = f"{e} ({exc})"
            if not missing:
                break
            time.sleep(1)
    finally:
        run.terminate()
        run.wait(30)
        prom_proc.terminate()
        prom_proc.wait(10)
    assert not missing, missing


def test_alert_rules_check_and_fire_as_specified():
    prometheus_binary()  # Debian's prometheus package brings promtool
    promtool = shutil.which("promtool")
    if promtool is None:
        if os.environ.get("CI"):
            pytest.fail("promtool is missing beside prometheus")
        pytest.skip("promtool is not installed")
    rules = REPO / "tools/grafana/alerts.yml"
    r = subprocess.run([promtool, "check", "rules", str(rules)], capture_output=True, text=True)
    assert r.returncode == 0 and "SUCCESS: 6 rules found" in r.stdout, r.stdout + r.stderr
    r = subprocess.run([promtool, "test", "rules", "alerts_test.yml"], cwd=REPO / "tests", capture_output=True, text=True)
    assert r.returncode == 0 and "SUCCESS" in r.stdout, r.stdout + r.stderr
    # the shipped scrape config loads these rules
    assert "alerts.yml" in yaml.safe_load((REPO / "tools/grafana/prometheus.yml").read_text())["rule_files"]
