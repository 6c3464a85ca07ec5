# pi0-style flow-matching action expert attending to the backbone prefix
name: flow
horizon: ${horizon}
preset: demo  # the README demo size on a 2-core CPU; recipes name their own preset
