"""Foundations: parameter specs (`params`), errors, batch helpers (`batch`),
`TimeSeries` (`timeseries`), params-file reading (`config`) and discrete-time
helpers (`discrete`). Imports no other rollservo package.
"""
