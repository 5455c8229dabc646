"""The tasks `envs.registry` simulates: scene names, reward, privileged info and object resets (`envs.base.Task`)."""
