"""jaxmdrl.methods"""
