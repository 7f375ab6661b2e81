"""spnets-gym: differentiable liquids for robot learning."""
__version__ = "0.1.0"
