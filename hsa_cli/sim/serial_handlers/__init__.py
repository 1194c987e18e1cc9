"""pyserial URL handlers of the simulated rig (``hsasim://NAME``; see hsa_cli.sim.serial_sim).

pyserial imports ``<package>.protocol_<scheme>`` for a URL ``<scheme>://...`` from each
package in ``serial.protocol_handler_packages``; hsa_cli.sim.serial_sim adds this one.
"""
