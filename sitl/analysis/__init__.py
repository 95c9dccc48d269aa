"""Studies over many flights: the Monte Carlo, the failure-transient envelope, the bound, the
model detector's study and the comparison table.
"""
