"""jaxmdrl.mcts"""
