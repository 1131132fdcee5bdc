# Three-lane highway (SPEC §3).
name: highway
id: TruckHighway-v0
