"""calibrate — fit Grigoryan's sand constants to measured peak and quasi-steady forces."""
