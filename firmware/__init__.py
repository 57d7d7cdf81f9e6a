"""What runs on the scooter's dsPIC boards: estimation, control and the boards' logic.

Outside `firmware.runtime`, nothing in here touches a socket, sleeps or reads a clock:
every object takes samples and time in and gives commands out, so the in-process
simulation and the CAN boards run the very same code. `firmware.runtime` is the emulated
dsPIC runtime that binds a board to its buses and its clock; it is the one place where
I/O and time live.
"""
