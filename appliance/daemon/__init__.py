# The appliance daemon: supervisor, systemd notification, devices and the assembly service.
