"""The task: the MDP of pushing and grasping (actions, environment, grasp, masks, PolicyNMS,
rewards, scene files)."""
