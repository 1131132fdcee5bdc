# Two-lane road with oncoming traffic (SPEC §3).
name: overtake
id: TruckOvertake-v0
