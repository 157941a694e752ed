"""open6dor"""
