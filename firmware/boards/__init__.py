"""The four boards of the scooter as pure logic: decoded frames and time in, frames out.

The runtime (`firmware.runtime`) binds a board to its buses; nothing in here touches a
socket or a clock.
"""
