"""The paper's search: ground plane, 9-part neighbourhood planning, tasks, ranking."""
