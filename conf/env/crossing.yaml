# Unsignalled crossing of a two-lane priority road (docs/environments.md, "TruckCrossing-v0").
name: crossing
