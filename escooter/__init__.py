"""The host side: the `escooter` command and everything that runs the emulated scooter.

This package is the composition root. It imports the firmware (`firmware/`), the emulated
hardware (`plant/`) and the frame database (`can_db/`); nothing imports it. It holds the
command line (`escooter.cli`, one module per subcommand), the node runner, the launcher and
its bus recorder, the in-process closed loop (`bench`, `sim`), the figures, the bridge, the
terminal HMI display and the emulated SLCAN adapter: tools around the boards, no part of a
dsPIC.
"""
