"""omnipq.losses"""
