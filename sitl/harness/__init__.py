"""Running flights: scenario files, the offline runner, the loopback harness with the real
processes, the impairment relay, report metrics and the real-firmware runners.
"""
