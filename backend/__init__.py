"""radarslam.backend"""
