# Agent1: lane-change decisions only, speed by IDM; actions {stay, left, right}.
name: agent1
