//! TDC001 / CR1-Z7 rotation stage over the Thorlabs APT protocol.
