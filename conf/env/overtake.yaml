# Two-lane road with oncoming traffic (docs/simulator.md, "Scenarios").
name: overtake
