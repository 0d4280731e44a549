"""omnipq.monitoring"""
