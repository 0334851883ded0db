"""Every long-running service's `/metrics`, scraped while a pipeline runs and parsed by a third-party parser.

The pipeline is real processes over a `temu router` on loopback: ingest (the simulator, 2 robots at 4× real
time) → window → infer (the shipped default model) → metrics, and the recorder beside them, each with
`--prometheus 127.0.0.1:0` (the bound address is read from its log) and `--summary FILE`. Each endpoint is parsed
with the pinned `prometheus_client` OpenMetrics parser (strict: a malformed exposition is an exception), its
families checked by name and type, and its counters are seen to move between two scrapes. The same figures
come back on the Zenoh control queryable `temu/v1/@control/<service>/<instance>/summary` and, at shutdown, in
the summary files; both validate (the pinned `jsonschema`) against the service's committed summary schema."""

import json
import re
import subprocess
import urllib.request

from jsonschema import Draft202012Validator
from prometheus_client.openmetrics.parser import text_string_to_metric_families

from ros2_kit import ROOT, TEMU, Router, Service, wait_until

MODEL = ROOT / "models/default/temu-default.onnx"
DASHBOARD = ROOT / "deploy/grafana/temu-fleet.json"

# Families a service leaves out while they would be empty: per-robot drops before any drop, the slip-onset
# scores without an onset model, the scores, the oracle and ρ before the first labelled episode.
CONDITIONAL = {"temu_window_input_dropped_total", "temu_infer_queue_dropped_total", "temu_metrics_onset", "temu_metrics_score",
               "temu_metrics_onset_to_alert_seconds", "temu_metrics_oracle_accuracy", "temu_metrics_modality_rho",
               "temu_metrics_lead_time_mean_seconds"}

# service → (command-line, {family: type}, the counter that must move, its summary field)
SERVICES = {
    "ingest": (["ingest", "--source", "sim", "--robots", "2", "--seed", "3", "--rate", "4"],
               {"temu_ingest_messages": "counter", "temu_ingest_payload_bytes": "counter", "temu_ingest_publish_errors": "counter",
                "temu_ingest_episodes": "counter"},
               "temu_ingest_messages", "messages"),
    "recorder": (["record", "--out", "{tmp}/archive"],
                 {"temu_recorder_messages": "counter", "temu_recorder_malformed": "counter", "temu_recorder_write_errors": "counter",
                  "temu_recorder_queued": "gauge", "temu_recorder_queued_bytes": "gauge"},
                 "temu_recorder_messages", "messages"),
    "window": (["window", "--spec", "{tmp}/spec.json"],
               {"temu_window_samples": "counter", "temu_window_windows": "counter", "temu_window_dropped": "counter",
                "temu_window_clock_resets": "counter", "temu_window_queued": "gauge", "temu_window_window_bytes": "gauge"},
               "temu_window_samples", "samples"),
    "infer": (["infer", "--model", str(MODEL)],
              {"temu_infer_windows": "counter", "temu_infer_predictions": "counter", "temu_infer_reloads": "counter",
               "temu_infer_queued": "gauge", "temu_infer_model": "info"},
              "temu_infer_predictions", "predictions"),
    "metrics": (["metrics", "--no-rerun"],
                {"temu_metrics_predictions": "counter", "temu_metrics_malformed": "counter", "temu_metrics_confusion": "counter",
                 "temu_metrics_robots": "gauge", "temu_metrics_latency_seconds": "histogram"},
                "temu_metrics_predictions", "predictions"),
}


def scrape(addr: str):
    with urllib.request.urlopen(f"http://{addr}/metrics", timeout=10) as r:
        assert r.status == 200
        assert r.headers["Content-Type"].startswith("application/openmetrics-text"), r.headers["Content-Type"]
        text = r.read().decode()
    assert text.endswith("# EOF\n"), text[-200:]
    return {f.name: f for f in text_string_to_metric_families(text)}


def value(families, name: str) -> float:
    f = families[name]
    return sum(s.value for s in f.samples if s.name == name + "_total")


def schema_of(service: str) -> Draft202012Validator:
    """The service's committed summary schema (schemas/json/summary/, derived from its summary type)."""
    schema = json.loads((ROOT / f"schemas/json/summary/{service}.schema.json").read_text())
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


def bound_address(log) -> str | None:
    m = re.search(r"Prometheus metrics on http://([0-9.]+:\d+)/metrics", log.read_text())
    return m.group(1) if m else None


def model_spec(path):
    """The default model's window spec (the windowing service must use the spec the model was trained on)."""
    path.write_text(subprocess.run([TEMU, "model", "spec", str(MODEL)], capture_output=True, text=True, check=True).stdout)


def test_every_service_exposes_parseable_moving_metrics(tmp_path):
    model_spec(tmp_path / "spec.json")
    router = Router()
    procs = {}
    try:
        # Downstream first, so that nothing the source publishes finds no one.
        for name in ["recorder", "metrics", "window", "infer", "ingest"]:
            args, *_ = SERVICES[name]
            args = [a.replace("{tmp}", str(tmp_path)) for a in args]
            log = tmp_path / f"{name}.log"
            procs[name] = Service([*args, "--prometheus", "127.0.0.1:0", "--summary", str(tmp_path / f"{name}.json"),
                                   *router.client_args()], log)

            def started(name=name, log=log):
                addr = bound_address(log)
                assert addr or procs[name].alive(), f"{name} exited:\n{log.read_text()}"
                return addr
            procs[name].addr = wait_until(started, 60, f"{name} to serve /metrics")
        first = {}
        for name, (_, families, counter, _) in SERVICES.items():
            # Until the service has counted something (the pipeline has reached it).
            fams = wait_until(lambda: (lambda f: f if value(f, counter) > 0 else None)(scrape(procs[name].addr)), 120,
                              f"{name}'s {counter} to count")
            for fam, kind in families.items():
                assert fam in fams, f"{name}: no {fam} in {sorted(fams)}"
                assert fams[fam].type == kind, f"{name}: {fam} is {fams[fam].type}, not {kind}"
            for f in fams.values():
                assert f.name.startswith(f"temu_{name}_"), f"{name} exposes {f.name}"
                assert f.documentation, f"{f.name} has no help"
            first[name] = value(fams, counter)

        # Counters move.
        for name, (_, _, counter, _) in SERVICES.items():
            wait_until(lambda: value(scrape(procs[name].addr), counter) > first[name], 120, f"{name}'s {counter} to move")

        # Latency histograms: cumulative buckets ending in +Inf = count, per stage, in seconds.
        lat = scrape(procs["metrics"].addr)["temu_metrics_latency_seconds"]
        stages = {s.labels["stage"] for s in lat.samples}
        assert {"window", "inference", "prediction_e2e"} <= stages, stages
        for stage in stages:
            buckets = [(float(s.labels["le"]), s.value) for s in lat.samples
                       if s.name.endswith("_bucket") and s.labels["stage"] == stage]
            count = next(s.value for s in lat.samples if s.name.endswith("_count") and s.labels["stage"] == stage)
            assert buckets[-1] == (float("inf"), count) and count > 0, (stage, buckets, count)
            assert all(a[1] <= b[1] for a, b in zip(buckets, buckets[1:])), (stage, buckets)
        infer_model = scrape(procs["infer"].addr)["temu_infer_model"].samples[0]
        assert infer_model.labels["model"] and infer_model.value == 1

        # The same figures on the control queryable, one reply per service.
        with router.session() as z:
            for name, (_, _, counter, field) in SERVICES.items():
                replies = list(z.get(f"temu/v1/@control/{name}/*/summary", timeout=10))
                assert len(replies) == 1, f"{name}: {len(replies)} replies"
                summary = json.loads(bytes(replies[0].ok.payload.to_bytes()))
                assert summary[field] >= first[name] > 0, (name, summary)
                schema_of(name).validate(summary)
        # Anything else is 404.
        try:
            urllib.request.urlopen(f"http://{procs['window'].addr}/other", timeout=10)
            raise AssertionError("/other answered")
        except urllib.error.HTTPError as e:
            assert e.code == 404

        # The Grafana dashboard uses only names the services expose.
        exposed = {smp.name for name in SERVICES for f in scrape(procs[name].addr).values() for smp in f.samples}
        exprs = [t["expr"] for p in json.loads(DASHBOARD.read_text())["panels"] for t in p.get("targets", [])]
        used = {n for e in exprs for n in re.findall(r"\btemu_[a-z0-9_]+", e)}
        assert used, "the dashboard queries nothing"
        assert not used - exposed - CONDITIONAL, f"the dashboard uses names no service exposes: {sorted(used - exposed - CONDITIONAL)}"

        # At shutdown, the summary files (upstream first, so downstream counts everything).
        last = {name: value(scrape(procs[name].addr), c) for name, (_, _, c, _) in SERVICES.items()}
        for name in ["ingest", "window", "infer", "metrics", "recorder"]:
            procs.pop(name).stop()
            summary = json.loads((tmp_path / f"{name}.json").read_text())
            schema_of(name).validate(summary)
            # … and by TEMU's own validator (the `jsonschema` crate), which refuses a summary missing a figure.
            ok = subprocess.run([TEMU, "schema", "validate", f"summary/{name}", str(tmp_path / f"{name}.json")], capture_output=True, text=True)
            assert ok.returncode == 0, ok.stdout + ok.stderr
            broken = tmp_path / f"{name}.broken.json"
            broken.write_text(json.dumps({k: v for k, v in summary.items() if k != SERVICES[name][3]}))
            bad = subprocess.run([TEMU, "schema", "validate", f"summary/{name}", str(broken)], capture_output=True, text=True)
            assert bad.returncode == 1 and SERVICES[name][3] in bad.stdout, bad.stdout + bad.stderr
            field = SERVICES[name][3]
            assert summary[field] >= last[name], (name, summary[field], last[name])
    finally:
        for p in procs.values():
            p.proc.kill()
        router.stop()
