"""relight"""
