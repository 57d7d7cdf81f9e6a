"""The fault campaign: every fault of the matrix injected into a real-time ride, measured.

`escooter campaign` runs each probe of `escooter.campaign.probes.PROBES` against its own
`escooter run --mode realtime --scenario ride` on private loopback ports (`ride`), injects
the fault once the scooter balances (a signal to a node's process, or frames from an
attacker on the same buses: `attacks`), and reads the recorder's candump logs afterwards
(`analysis`): when the first safety reaction showed on the bus (detection), when every wheel
still driving was at zero torque (reaction), how many of an attacker's frames reached a
motor, whether the rider fell, and the run's exit code. Time stamps are the recorder's, on
this host's clock, as is the moment of injection.
"""
