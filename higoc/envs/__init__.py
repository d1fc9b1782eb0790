"""The world: tasks (driving scenes, point mazes), behaviour policies and the evaluation protocol."""
