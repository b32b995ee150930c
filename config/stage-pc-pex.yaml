# The stage PC: Interface PEX-340216 (DA) and PEX-632104 (counter), MR-J5-10A in torque mode.
# Check every driver.pex number against the installed vendor headers and the amplifier's
# parameters before the first run (README, "Running on the stage PC").
controller:
  kind: dob_pid
  Ts: 0.01
  gains: {Kp: 12.0, Ki: 0.25, Kd: 0.030}
  observer: {Lx: [2.7118, 199.2800], Ld: -380.4456}
plant:
  Ap: [[1.0, 0.0085], [0.0, 0.7118]]
  Bp: [0.0013, 0.2398]
  Cp: [1.0, 0.0]
crypto:
  gamma_phi: 1.0e15
  gamma_xi: 1.0e16
  u_bound_amperes: 10.0
keys:
  public: /etc/khe-stage/keys/pk.json
  decryption: /etc/khe-stage/keys/skd.json      # daemon only: delete this line in the controller's copy
  homomorphic: /etc/khe-stage/keys/skh.json
  enc_phi: /etc/khe-stage/keys/phi.enc.json
transport:
  address: unix:/run/khe-stage/controller.sock
daemon:
  reply_deadline_s: 0.006
  on_fault: latch                  # on hardware an operator re-arms (SIGUSR1) after any fault
  consistency_check: true
  log_csv: /var/log/khe-stage/cycles.csv
  realtime: {required: true, priority: 80, cpus: [3], mlockall: true, gc_freeze: true}
controller_process:
  realtime: {required: true, priority: 70, cpus: [2], mlockall: true, wait: block}  # a spinning SCHED_FIFO task would starve CPU 2
metrics:
  enabled: true
reference:
  profile: paper
  duration_s: 10.0
driver:
  name: pex
  pex:
    da_library: /usr/lib/libgpg3300.so
    counter_library: /usr/lib/libgpg6204.so
    da_device: 1
    da_channel: 1
    da_range: bipolar_10v
    amperes_per_volt: 0.45           # I_max 3.6 A at 8 V with PC13 = 100 %: NOT confirmed for MR-J5
    current_polarity: 1
    max_current_amperes: 3.6
    counter_device: 1
    counter_channel: 1
    counter_mode: 6                  # A/B ×4
    counter_direction: 0
    counts_per_rev: 67108864         # set from PA15 and the ×4 mode
    lead_m: 0.010
  sim:
    travel_m: 1.25                   # also the hardware test's sanity bound
