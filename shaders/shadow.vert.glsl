#version 330 core
// The contact-shadow pass: meshes seen from straight above, onto the ground's square.
uniform vec2 u_center;   // (x, z) of the square's centre
uniform float u_half;    // its half size, metres
uniform float u_ground;  // the ground's height
in vec3 in_position;
out float v_height;
void main() {
    v_height = in_position.y - u_ground;
    gl_Position = vec4((in_position.x - u_center.x) / u_half, (in_position.z - u_center.y) / u_half, 0.0, 1.0);
}
