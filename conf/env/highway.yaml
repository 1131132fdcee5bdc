# Three-lane highway (docs/simulator.md, "Scenarios").
name: highway
