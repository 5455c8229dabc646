"""The tasks `envs.registry` simulates: scene names, reward, privileged info and object resets (`envs.base.Task`):
`peg_insert` (and its `peg_reach` variant), `cable_route`, `object_relocation`."""
