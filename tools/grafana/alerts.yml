# Prometheus alerting rules for khe-stage (load with `rule_files` in prometheus.yml).
# Checked by the tests with `promtool check rules` and `promtool test rules tests/alerts_test.yml`.
groups:
  - name: khe-stage
    rules:
      - alert: KheStageAttackDetected
        # an error symbol ⊥ (or a consistency failure) in the last minute: the loop wrote 0 A for it
        expr: sum by (instance, component, where) (increase(khe_stage_detections_total[1m])) > 0
        labels:
          severity: critical
        annotations:
          summary: "⊥ detected for component {{ $labels.component }} ({{ $labels.where }}): the stage was held at 0 A"
      - alert: KheStageLatched
        # on_fault: latch holds 0 A until an operator re-arms (systemctl kill -s SIGUSR1 khe-stage-daemon)
        expr: khe_stage_latched == 1
        labels:
          severity: critical
        annotations:
          summary: "the daemon is latched at 0 A and waits to be re-armed"
      - alert: KheStageMissRate
        # more than 1 % of periods missed a deadline over 5 minutes (daemon.verdict.max_miss_fraction)
        expr: rate(khe_stage_deadline_misses_total[5m]) / rate(khe_stage_cycles_total[5m]) > 0.01
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of periods missed their deadline"
      - alert: KheStageControllerDown
        # the controller process is not scraped, or the daemon has no link to it
        expr: up{job="khe-stage-controller"} == 0 or khe_stage_controller_connected == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "the controller is down or unreachable: the stage is at 0 A"
      - alert: KheStageNoCycles
        # the daemon is up but its loop does not run (stalled, or never started)
        expr: up{job="khe-stage-daemon"} == 1 and rate(khe_stage_cycles_total[1m]) == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "the daemon runs no control cycles"
      - alert: KheStageDaemonDown
        expr: up{job="khe-stage-daemon"} == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "the daemon is not scraped (stopped or crashed); ExecStopPost wrote 0 A"
