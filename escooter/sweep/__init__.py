"""`escooter sweep`: many runs of the closed loop over a grid and/or a Monte Carlo of scenario
fields, on a local process pool or a Dask cluster."""
