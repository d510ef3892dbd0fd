"""A fake of the AssistiveGym fork for the tests: see assistive_gym.envs."""
