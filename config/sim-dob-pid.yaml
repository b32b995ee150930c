# The paper's encrypted DOB-based PID on the simulated stage (friction on).
# Every key, its unit and default: README, "Configuration reference".
controller:
  kind: dob_pid
  Ts: 0.01                 # s
  gains: {Kp: 12.0, Ki: 0.25, Kd: 0.030}
  observer: {Lx: [2.7118, 199.2800], Ld: -380.4456}
plant:                     # design model: the paper's printed A_p, B_p (ZOH of 28.288/(s(s+34)) at 10 ms)
  Ap: [[1.0, 0.0085], [0.0, 0.7118]]
  Bp: [0.0013, 0.2398]
  Cp: [1.0, 0.0]
crypto:
  gamma_phi: 1.0e15
  gamma_xi: 1.0e16
  u_bound_amperes: 10.0
keys:
  public: ../run/keys/pk.json
  decryption: ../run/keys/skd.json
  homomorphic: ../run/keys/skh.json
  enc_phi: ../run/keys/phi-dob-pid.enc.json
  bits: 120
transport:
  address: unix:/tmp/khe-stage-controller.sock
daemon:
  reply_deadline_s: 0.006
  on_fault: resume
  state_deadline_s: 0.008
  # A 2-core laptop or CI machine: the loop on CPU 0 under SCHED_FIFO, sleeping in the kernel.
  # Where FIFO is not allowed (not root, no RLIMIT_RTPRIO) it says so at start-up and runs
  # SCHED_OTHER, spinning on its CPU instead (wait: auto).  A refused setting only warns.
  # keep_awake: an idle-priority busy process on the CPU, so that a VM's vCPU never halts
  # between periods (a halted vCPU wakes 0.1-1 ms late); drop it on bare metal.
  realtime: {priority: 80, cpus: [0], keep_awake: true}
controller_process:
  realtime: {priority: 70, cpus: [1], keep_awake: true}   # ... and the controller on CPU 1, the same way
reference:
  profile: paper
  duration_s: 10.0
driver:
  name: sim
  sim:
    coulomb_friction_amperes: 0.02
    static_friction_amperes: 0.024
