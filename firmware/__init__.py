"""What runs on the scooter's dsPIC boards: estimation, control and the boards' logic.

Nothing in here touches a socket, sleeps or reads a global clock: every object takes samples
and time in and gives commands out, so the in-process simulation and the CAN boards run the
very same code.
"""
