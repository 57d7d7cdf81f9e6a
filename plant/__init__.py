"""The hardware the boards touch, emulated: body, rider, wheels, BLDC motors, sensors,
pushes, the scenarios that drive them, the trajectory and metrics of a run, and the plant
as a board on the buses. The programs that run it all live in `escooter`."""
