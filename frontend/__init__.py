"""radarslam.frontend"""
