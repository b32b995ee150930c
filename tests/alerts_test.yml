# promtool test rules: each alert fires on the series that should raise it, and not on a healthy run.
rule_files:
  - ../tools/grafana/alerts.yml
evaluation_interval: 15s
tests:
  - interval: 15s
    input_series:
      # a healthy minute, then one ⊥ on component 6.1.2 at eval
      - series: 'khe_stage_detections_total{job="khe-stage-daemon", instance="d", component="6.1.2", where="eval"}'
        values: '0 0 0 0 1 1 1 1 1 1 1 1'
      - series: 'khe_stage_latched{job="khe-stage-daemon", instance="d"}'
        values: '0 0 0 0 0 0 1 1 1 1 1 1'
      - series: 'up{job="khe-stage-daemon", instance="d"}'
        values: '1 1 1 1 1 1 1 1 1 1 1 1'
      - series: 'up{job="khe-stage-controller", instance="c"}'
        values: '1 1 1 1 1 1 1 1 0 0 0 0'
      - series: 'khe_stage_controller_connected{job="khe-stage-daemon", instance="d"}'
        values: '1 1 1 1 1 1 1 1 1 1 1 1'
      # 100 cycles per second throughout
      - series: 'khe_stage_cycles_total{job="khe-stage-daemon", instance="d"}'
        values: '0+1500x11'
      - series: 'khe_stage_deadline_misses_total{job="khe-stage-daemon", instance="d"}'
        values: '0+1x11'
    alert_rule_test:
      - eval_time: 30s
        alertname: KheStageAttackDetected
        exp_alerts: []
      - eval_time: 75s
        alertname: KheStageAttackDetected
        exp_alerts:
          - exp_labels: {severity: critical, instance: d, component: "6.1.2", where: eval}
            exp_annotations:
              summary: "⊥ detected for component 6.1.2 (eval): the stage was held at 0 A"
      - eval_time: 75s
        alertname: KheStageLatched
        exp_alerts: []
      - eval_time: 105s
        alertname: KheStageLatched
        exp_alerts:
          - exp_labels: {severity: critical, job: khe-stage-daemon, instance: d}
            exp_annotations: {summary: "the daemon is latched at 0 A and waits to be re-armed"}
      - eval_time: 165s
        alertname: KheStageMissRate  # 1 miss in 1500 cycles: 0.07 %, below 1 %
        exp_alerts: []
      - eval_time: 120s
        alertname: KheStageControllerDown  # down since 120 s, not yet for 30 s
        exp_alerts: []
      - eval_time: 165s
        alertname: KheStageControllerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: khe-stage-controller, instance: c}
            exp_annotations: {summary: "the controller is down or unreachable: the stage is at 0 A"}
      - eval_time: 165s
        alertname: KheStageNoCycles
        exp_alerts: []
  - interval: 15s
    input_series:
      # a stalled loop with 5 % misses before it: both alerts
      - series: 'up{job="khe-stage-daemon", instance="d"}'
        values: '1x30'
      - series: 'khe_stage_cycles_total{job="khe-stage-daemon", instance="d"}'
        values: '0+1500x20 30000x10'
      - series: 'khe_stage_deadline_misses_total{job="khe-stage-daemon", instance="d"}'
        values: '0+75x20 1500x10'
    alert_rule_test:
      - eval_time: 4m
        alertname: KheStageMissRate
        exp_alerts:
          - exp_labels: {severity: warning, job: khe-stage-daemon, instance: d}
            exp_annotations: {summary: "5% of periods missed their deadline"}
      - eval_time: 7m
        alertname: KheStageNoCycles
        exp_alerts:
          - exp_labels: {severity: critical, job: khe-stage-daemon, instance: d}
            exp_annotations: {summary: "the daemon runs no control cycles"}
