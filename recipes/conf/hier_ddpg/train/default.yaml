# @package _global_
# The settings of conf/hier_ddpg.yaml as they are.
{}
