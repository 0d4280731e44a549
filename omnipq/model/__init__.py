"""omnipq.model"""
