# A CANopen CiA 402 servo drive on can0, cyclic synchronous torque mode.  For a dry run without a
# drive, set interface: virtual and simulate_drive: true.
controller:
  kind: dob_pid
  Ts: 0.01
  gains: {Kp: 12.0, Ki: 0.25, Kd: 0.030}
  observer: {Lx: [2.7118, 199.2800], Ld: -380.4456}
plant:
  Ap: [[1.0, 0.0085], [0.0, 0.7118]]
  Bp: [0.0013, 0.2398]
crypto:
  gamma_phi: 1.0e15
  gamma_xi: 1.0e16
  u_bound_amperes: 10.0
keys:
  public: ../run/keys/pk.json
  decryption: ../run/keys/skd.json
  homomorphic: ../run/keys/skh.json
  enc_phi: ../run/keys/phi-can.enc.json
transport:
  address: unix:/tmp/khe-stage-controller-can.sock
daemon:
  on_fault: latch
reference:
  profile: paper
driver:
  name: can
  can:
    interface: socketcan
    channel: can0
    node_id: 1
    rated_current_amperes: 1.2       # HK-KT13W rated current: 1000 ‰ of target torque
    max_current_amperes: 3.6
    counts_per_rev: 67108864
    lead_m: 0.010
    reply_timeout_s: 0.002
