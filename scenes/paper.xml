<?xml version="1.0" encoding="utf-8"?>
<!-- The paper camera as a Mitsuba 3 scene. Every number lives in the config the sensor names
     (relative to this file); the particle field is set per image through traverse().
     Load with lfsim.scene.load_scene("scenes/paper.xml"), or with mi.load_file once
     lfsim.mitsuba_env.use_variant() has registered the plugins. -->
<scene version="3.0.0">
    <sensor type="lfsim_plenoptic">
        <string name="config" value="../configs/paper.toml"/>
        <sampler type="independent">
            <integer name="sample_count" value="1"/>
        </sampler>
    </sensor>
    <emitter type="lfsim_particles" id="particles"/>
</scene>
