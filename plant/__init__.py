"""The hardware the boards touch, emulated: body, rider, wheels, BLDC motors, sensors,
pushes, scenarios, and the bench that runs them."""
