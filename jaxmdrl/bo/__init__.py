"""jaxmdrl.bo"""
