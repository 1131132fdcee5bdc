# Uniform experience replay, as in the paper (Hoel et al. 2018, Sect. II-C.3). The PER fields
# of the schema (truck_lanes.agents.config.ReplayConfig) are unused.
name: uniform
