Header header
pedsim_msgs/AgentState[] agent_states
