from baselines.policies import FunnelLinPolicy
def make(task): return FunnelLinPolicy(task)
