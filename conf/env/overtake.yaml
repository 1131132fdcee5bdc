# Two-lane road with oncoming traffic (docs/simulator.md, "Scenarios").
name: overtake
id: TruckOvertake-v0
