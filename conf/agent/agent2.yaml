# Agent2: lane and speed; actions {keep, -2, -9, +2 m/s², left, right}.
name: agent2
