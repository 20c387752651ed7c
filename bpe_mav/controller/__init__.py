"""Per-vehicle controller processes: neighbour relay, bring-up, the control step."""
