"""radarslam.eval"""
