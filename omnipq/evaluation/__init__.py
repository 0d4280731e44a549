"""omnipq.evaluation"""
