"""omnipq.data"""
